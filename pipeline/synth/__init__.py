"""Synthetic NOCS data generator (docs/data_generator.md).

* :mod:`.shapes` — procedural trimesh shapes of the six categories, in their NOCS frames.
* :mod:`.scene` — scene descriptions: placement, camera, lights, materials (no Blender).
* :mod:`.render` — turns a scene description into images with bpy/Cycles (imported only in workers).
* :mod:`.generate` — datasets: worker processes, resume record, manifest.
* :mod:`.sequence` — a static scene seen along a smooth camera path.
* :mod:`.prepare` — ``_label.pkl`` from raw NOCS-layout data (Umeyama of NOCS against depth).
"""
