"""Torch building blocks of the segmentation models (no file I/O). Filled by the model issues."""
