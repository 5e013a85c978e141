"""The application layer of LaPose Studio, on top of the bpy-free core ``lapose``.

Sub-packages: ``run`` (``lapose run``: frames in, poses and exports out), ``batch`` (many
sequences, locally or on Ray), ``detector`` (the built-in instance segmentation), ``synth``
(synthetic NOCS data with Blender), ``cli`` (the ``lapose`` command; ``python -m pipeline`` is
the same), and ``api`` (the scripting facade).  Imports run one way: ``pipeline`` imports
``lapose``, never the reverse; the Blender add-on imports neither (tests/test_architecture.py).
"""
