"""Figures: recall-vs-GFLOPs curves (Fig. 1), merge maps (Fig. 5/6), importance maps (Fig. 4).

Drawn on ``matplotlib.figure.Figure`` objects and written to files, never through pyplot: importing
or using this package leaves matplotlib's backend, and any window of the user's, as they are."""

from .curves import plot_curves
from .merge_map import group_colors, merge_map_rgb, show

__all__ = ["group_colors", "merge_map_rgb", "plot_curves", "show"]
