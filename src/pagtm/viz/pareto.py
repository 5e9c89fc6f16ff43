"""Quality against measured latency of every configuration ``pagtm tune`` evaluated, the Pareto
front joined, the choice marked, each method in its own colour and the unreduced model's input
sizes as their own curve."""

from __future__ import annotations

import json
from pathlib import Path

from .curves import style_of
from .save import save_figure


def load_tune(path: str | Path) -> dict:
    """tune.json written by ``pagtm tune``; a ValueError names a file that is not one."""
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or "points" not in data or "reference" not in data:
        raise ValueError(f"{path} is not a tune.json from `pagtm tune` (no points / reference)")
    return data


def plot_pareto(data: dict, out: str | Path) -> Path:
    """One panel: x ms per image at the tuned batch size, y the tune's quality (%) with its 95%
    interval; the evaluated points only (pruned ones have no quality)."""
    from matplotlib.figure import Figure

    from ..vpr.evaluate import RESIZE

    points = [data["reference"]] + [p for p in data["points"] if p.get("quality") is not None]
    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.add_subplot()
    methods = sorted({p["method"] for p in points}, key=lambda m: (m != "none", m))
    for i, method in enumerate(methods):
        pts = sorted((p for p in points if p["method"] == method), key=lambda p: p["ms_per_image"])
        color, marker, label = style_of(RESIZE if method == "none" else method, i)
        xs, ys = [p["ms_per_image"] for p in pts], [p["quality"] for p in pts]
        err = [[y - p["ci95"][0] for y, p in zip(ys, pts)], [p["ci95"][1] - y for y, p in zip(ys, pts)]]
        ax.errorbar(xs, ys, yerr=err, fmt=marker, color=color, label="unreduced, input sizes" if method == "none"
                    else label, alpha=0.8, capsize=2, linestyle="-" if method == "none" else "none")
    front = sorted((p for p in points if p.get("front") or p is data["reference"]), key=lambda p: p["ms_per_image"])
    ax.plot([p["ms_per_image"] for p in front], [p["quality"] for p in front], color="k", linewidth=1,
            linestyle="--", label="Pareto front")
    if data.get("choice"):
        c = data["choice"]
        ax.scatter([c["ms_per_image"]], [c["quality"]], s=180, facecolors="none", edgecolors="k", linewidths=1.5,
                   label=f"chosen: {c['label']}", zorder=5)
    if data.get("budget_ms"):
        ax.axvline(data["budget_ms"], color="0.5", linewidth=0.8, linestyle=":", label=f"budget {data['budget_ms']:g} ms")
    ax.set_xlabel(f"ms per image, batch {data.get('batch_size', '?')} (measured)")
    ax.set_ylabel(f"{data.get('quality', 'quality')} (%)")
    machine = (data.get("env") or {}).get("cpu_model", "")
    ax.set_title(f"pagtm tune: {machine}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return save_figure(fig, out)
