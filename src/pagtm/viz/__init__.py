"""Figures: recall-vs-GFLOPs curves (Fig. 1), merge maps (Fig. 5/6), importance maps (Fig. 4)."""

import matplotlib

matplotlib.use("Agg")  # files only, never a window

from .curves import plot_curves  # noqa: E402
from .merge_map import group_colors, merge_map_rgb, show  # noqa: E402

__all__ = ["group_colors", "merge_map_rgb", "plot_curves", "show"]
