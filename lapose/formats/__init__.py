"""File formats, one module per format (numpy only where possible; import-light on purpose).

* :mod:`.poses` — ``poses.jsonl`` per-frame 9DoF poses (schema ``poses_schema.json``,
  docs/pose_format.md), shared by the pipeline and the Blender add-on.

Import the module you need (``from lapose.formats import poses``); this package imports nothing.
"""
