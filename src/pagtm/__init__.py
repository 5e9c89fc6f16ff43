"""pagtm: training-free token merging for DINOv2 visual place recognition."""

__version__ = "0.1.0"
