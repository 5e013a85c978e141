"""``lapose run``: image sequences in, per-frame 9DoF poses and 3D boxes out.

Stages (one module each): :mod:`.inputs` (frames), :mod:`.camera` (intrinsics),
:mod:`.detections` (instance masks from a file), :mod:`.tracking`, :mod:`.scale`,
:mod:`.smoothing`, :mod:`.exports`, :mod:`.overlays`, :mod:`.manifest` (resume) and
:mod:`.runner`, which ties them together.
"""
