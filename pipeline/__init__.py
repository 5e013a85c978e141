"""Headless pipelines of LaPose Studio (torch-side code; the Blender add-on never imports this)."""
