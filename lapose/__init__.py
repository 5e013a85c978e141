"""LaPose Studio: RGB-only category-level 9DoF object pose (LaPose, ECCV 2024) for video and Blender.

Sub-packages: ``geometry`` and ``categories`` (conventions, numpy only), ``formats`` (file
formats, numpy only), ``model`` and ``losses`` (torch), ``evaluation`` (metrics),
``data`` and ``training`` (torch).  The core imports nothing of ``pipeline`` (the application
layer: runs, synthetic data, detector, the ``lapose`` command and the scripting API) nor of the add-on.
"""
__version__ = "0.1.0"
