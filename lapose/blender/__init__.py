"""Thin helpers over Blender's Python API shared by the data generator and the add-on.

They take the ``bpy`` module as an argument instead of importing it, so importing this package
never needs Blender; the add-on vendors it like the other numpy-only modules.
"""
