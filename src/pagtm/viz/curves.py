"""Recall@1 against GFLOPs, one curve per method, one panel per aggregator (Fig. 1)."""

from __future__ import annotations

import json
from pathlib import Path

from .save import save_figure

STYLE = {"tome": ("tab:blue", "o", "ToMe"), "tofu": ("tab:red", "s", "ToFu"), "pagtm": ("tab:green", "^", "PAGTM (ours)")}


def plot_curves(table: dict, flops: dict[tuple[str, float], float], out: str | Path, metric: str = "R@1",
                flops_label: str = "GFLOPs per image") -> Path:
    """table: ``pagtm table`` JSON; flops: (method, r) -> GFLOPs (r = 0 for the baseline)."""
    import matplotlib.pyplot as plt

    rows = table["rows"]
    aggs = table.get("aggregators") or sorted({k.split("_R@")[0] for r in rows for k in r if "_R@" in k})
    fig, axes = plt.subplots(1, len(aggs), figsize=(4.6 * len(aggs), 3.9), squeeze=False)
    base = next((r for r in rows if r["method"] == "none"), None)
    for ax, agg in zip(axes[0], aggs):
        key = f"{agg}_{metric}"
        for method, (color, marker, label) in STYLE.items():
            pts = [(flops[(method, r["r"])], r[key], r["r"]) for r in rows if r["method"] == method]
            if base is not None and pts:
                pts.append((flops[("none", 0.0)], base[key], 0.0))
            pts.sort()
            if not pts:
                continue
            xs, ys, rs = zip(*pts)
            ax.plot(xs, ys, marker=marker, color=color, label=label, linewidth=1.6, markersize=5)
            if method == "pagtm":
                for x, y, r in pts:
                    ax.annotate(f"r={r:g}", (x, y), textcoords="offset points", xytext=(4, -11), fontsize=7, color="0.35")
        if base is not None:
            ax.axhline(base[key], color="0.6", linestyle=":", linewidth=1, label="no reduction")
        ax.set_title(f"{agg.upper()} aggregator", fontsize=11)
        ax.set_xlabel(flops_label)
        ax.set_ylabel(f"Recall@{metric.split('@')[1]} (%)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=9, frameon=False)
    model = str(table.get("model", "")).split(":")[0]
    fig.suptitle(f"{table.get('dataset', '')}: {metric} vs compute ({model}, {table.get('image_size', '')} px)", fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return save_figure(fig, out, dpi=120)


def flops_for(table: dict, bench: dict | None, arch: str = "dinov2_vits14", convention: str = "paper") -> dict:
    """GFLOPs per (method, r) from a ``pagtm bench`` JSON, else counted now for ``arch``."""
    field = "paper_gmacs" if convention == "paper" else "gflops"
    if bench is not None:
        return {(r["method"] if r["r"] else "none", float(r["r"])): r[field] for r in bench["rows"]}
    import torch

    from .. import merging, models
    from ..bench import count_flops

    size = int(table.get("image_size", 322))
    model = models.create_model(arch)
    x = torch.randn(1, 3, size, size)
    out = {}
    for r in table["rows"]:
        method, ratio = r["method"], float(r["r"])
        if (method, ratio) in out:
            continue
        if method != "none":
            merging.apply(model, method, ratio, **(r.get("options") or {}))
        f = count_flops(model, x)
        merging.remove(model)
        out[(method if method != "none" else "none", ratio)] = f.paper_gmacs() if convention == "paper" else f.gflops()
    return out


def load_json(path: str | Path) -> dict:
    return json.loads(Path(path).read_text())
