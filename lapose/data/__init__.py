"""Data preparation shared by training and inference (numpy + OpenCV; the loaders use torch)."""
