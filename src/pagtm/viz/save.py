"""Writing figures: the file asked for, plus an SVG beside a PNG."""

from __future__ import annotations

from pathlib import Path


def save_figure(fig, out: str | Path, dpi: int = 120) -> Path:
    """Save ``fig`` (a ``matplotlib.figure.Figure``) to ``out``, and ``out.svg`` when out is a PNG."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    if out.suffix.lower() == ".png":
        fig.savefig(out.with_suffix(".svg"))
    return out
