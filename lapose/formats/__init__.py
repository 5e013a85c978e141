"""File formats, one module per format (numpy only where possible; import-light on purpose).

* :mod:`.poses` — ``poses.jsonl`` per-frame 9DoF poses (schema ``poses_schema.json``,
  docs/pose_format.md), shared by the pipeline and the Blender add-on.
* :mod:`.nocs_dataset` — the NOCS CAMERA25/REAL275 per-image layout (color, coord, mask,
  depth, meta, label pkl, list files, ``camera.json``; docs/data_generator.md).
* :mod:`.nocs_results` — NOCS-format results pkls consumed by the metrics (docs/metrics.md).
* :mod:`.check_set` — ``boxes.json`` of a real-photo check set (hand-drawn boxes per photo,
  with source and licence; ``examples/real_photos/``).
* :mod:`.png` — a numpy PNG writer for code that runs without OpenCV (the add-on).
* :mod:`.coco` — COCO instance annotations / results JSON (RLE and polygon masks, categories).
* :mod:`.bop` — BOP camera files (``camera*.json``, ``scene_camera.json``) and the BOP'19 results CSV.
* :mod:`.detections` — the instance record every detections source yields.
* :mod:`.image` — still images (PNG, JPEG, EXR, TIFF) read as uint8 RGB with OpenImageIO.
* :mod:`.world` — ``world.json`` of a fused sequence; :mod:`.atomic` — atomic writes;
  :mod:`.safe_pickle` — the restricted unpickler for every user pickle.

Import the module you need (``from lapose.formats import poses``); this package imports nothing.
"""
