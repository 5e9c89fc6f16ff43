"""Recall@1 against GFLOPs, one curve per method, one panel per aggregator (Fig. 1)."""

from __future__ import annotations

import json
from pathlib import Path

from .save import save_figure

_EXTRA = [("tab:brown", "P"), ("tab:pink", "X"), ("tab:olive", "*"), ("tab:cyan", "h"), ("tab:gray", "p")]
MIN_SPAN = 10.0  # recall points: a panel's y-axis never zooms in so far that 1 point looks like a cliff


def style_of(method: str, index: int) -> tuple[str, str, str]:
    """(colour, marker, label) of a method as its class declares them (``style``, ``label``);
    a method without a style, or a name no method has, gets one of its own, never none."""
    from ..merging import registry
    from ..vpr.evaluate import BACKBONE, RESIZE

    if method == RESIZE:
        return "0.35", "s", "unreduced, smaller input"
    if method == BACKBONE:
        return "0.15", "D", "smaller backbone"
    try:
        cls = registry.method_class(method)
    except ValueError:
        cls = None
    color, marker = (cls.style if cls is not None and cls.style else None) or _EXTRA[index % len(_EXTRA)]
    return color, marker, cls.display_name() if cls is not None else method


def axis_label(convention: str) -> str:
    if convention == "paper":
        return "GMACs per image (paper convention: linear layers, patch embedding, merging)"
    return "GFLOPs per image (full count, attention included)"


def _y_limits(values: list[float]) -> tuple[float, float]:
    lo, hi = min(values), max(values)
    if hi - lo < MIN_SPAN:
        mid = (hi + lo) / 2
        lo, hi = mid - MIN_SPAN / 2, mid + MIN_SPAN / 2
    pad = 0.08 * (hi - lo)
    return max(0.0, lo - pad), min(100.0, hi + pad)


def plot_curves(table: dict, flops: dict[tuple[str, float], float], out: str | Path, metric: str = "R@1",
                flops_label: str = "GMACs per image") -> Path:
    """table: ``pagtm table`` JSON; flops: (method, r) -> compute (or measured ms) per image (r = 0
    for the baseline).

    One shared y-axis of at least ``MIN_SPAN`` points, so panels compare at a glance."""
    from matplotlib.figure import Figure

    rows = table["rows"]
    aggs = table.get("aggregators") or sorted({k.split("_R@")[0] for r in rows for k in r if "_R@" in k})
    methods = list(dict.fromkeys(r["method"] for r in rows if r["method"] != "none"))
    fig = Figure(figsize=(4.6 * len(aggs), 4.1))
    axes = fig.subplots(1, len(aggs), squeeze=False, sharey=True)
    base = next((r for r in rows if r["method"] == "none"), None)
    ys_all = [r[f"{a}_{metric}"] for r in rows for a in aggs]
    for ax, agg in zip(axes[0], aggs):
        key = f"{agg}_{metric}"
        for i, method in enumerate(methods):
            color, marker, label = style_of(method, i)
            pts = [(flops[(method, r["r"])], r[key], r["r"]) for r in rows if r["method"] == method]
            if base is not None and pts:
                pts.append((flops[("none", 0.0)], base[key], 0.0))
            pts.sort()
            xs, ys, rs = zip(*pts)
            ax.plot(xs, ys, marker=marker, color=color, label=label, linewidth=1.6, markersize=5)
            if i == len(methods) - 1:
                for x, y, r in pts:
                    ax.annotate(f"r={r:g}", (x, y), textcoords="offset points", xytext=(3, -11), fontsize=7,
                                color="0.35", annotation_clip=False)
        if base is not None:
            ax.axhline(base[key], color="0.6", linestyle=":", linewidth=1, label="no reduction")
        ax.set_title(f"{agg.upper()} aggregator", fontsize=11)
        ax.set_xlabel(flops_label, fontsize=8)
        ax.margins(x=0.12)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"Recall@{metric.split('@')[1]} (%)")
    axes[0][0].set_ylim(*_y_limits(ys_all))
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=9, frameon=False)
    model = str(table.get("model", "")).split(":")[0]
    what = "measured latency" if flops_label.startswith("ms") else "compute"
    fig.suptitle(f"{table.get('dataset', '')}: {metric} vs {what} ({model}, {table.get('image_size', '')} px)", fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return save_figure(fig, out, dpi=120)


def flops_for(table: dict, bench: dict | None, arch: str = "dinov2_vits14", convention: str = "paper") -> dict:
    """GFLOPs per (method, r) from a ``pagtm bench`` JSON, the rest counted now for ``arch`` (the
    equal-FLOPs rows, method "resize", at their own input size; a smaller backbone's row, method
    "backbone", on its own architecture)."""
    from ..vpr.evaluate import BACKBONE, RESIZE

    field = "paper_gmacs" if convention == "paper" else "gflops"
    out = {}
    if bench is not None:
        out = {(r["method"] if r["r"] else "none", float(r["r"])): r[field] for r in bench["rows"]
               if r["method"] != BACKBONE}  # a smaller backbone's row is counted below, on its own architecture
    import torch

    from .. import merging, models
    from ..bench import count_flops

    size = int(table.get("image_size", 322))
    model = models.create_model(arch)
    x = torch.randn(1, 3, size, size)
    for r in table["rows"]:
        method, ratio = r["method"], float(r["r"])
        if (method, ratio) in out:
            continue
        if method == RESIZE:  # the unreduced model at a smaller input
            side = int(r["image_size"])
            f = count_flops(model, torch.randn(1, 3, side, side))
        elif method == BACKBONE:  # a smaller DINOv2, unreduced at the table's input
            f = count_flops(models.create_model(r["backbone"]), x)
        else:
            with merging.patched(model, method, ratio, **(r.get("options") or {})):
                f = count_flops(model, x)
        out[(method, ratio)] = f.paper_gmacs() if convention == "paper" else f.gflops()
    return out


def latency_for(table: dict, batch: int) -> dict[tuple[str, float], float]:
    """Measured ms per image at ``batch`` per (method, r) of a ``pagtm table --timed`` JSON."""
    key = f"ms_b{batch}"
    missing = [r.get("label") or r["method"] for r in table["rows"] if key not in r]
    if missing:
        timed = sorted({int(k[4:]) for r in table["rows"] for k in r if k.startswith("ms_b")})
        have = f"it was timed at batch {', '.join(map(str, timed))}" if timed else "run pagtm table --timed"
        raise ValueError(f"no measured latency at batch {batch} for {', '.join(missing)}: {have}")
    return {(r["method"], float(r["r"])): float(r[key]) for r in table["rows"]}


def latency_label(table: dict, batch: int) -> str:
    machine = (table.get("timing") or {}).get("machine", "")
    return f"ms per image at batch {batch}, measured" + (f" ({machine})" if machine else "")


def load_json(path: str | Path) -> dict:
    return json.loads(Path(path).read_text())


def load_table(path: str | Path, kind: str = "table") -> dict:
    """A ``pagtm table`` (or ``bench``) JSON file, checked: a clear ValueError for anything else."""
    produced_by = "pagtm table" if kind == "table" else "pagtm bench"
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{path} is not a JSON file ({exc}); pass the {kind}.json written by {produced_by}") from None
    rows = data.get("rows") if isinstance(data, dict) else None
    if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) and "method" in r and "r" in r for r in rows):
        raise ValueError(f"{path} holds no result rows; pass the {kind}.json written by {produced_by}")
    found = data.get("kind")
    if not found:  # files written before "kind" existed: the command line says
        words = str(data.get("command", "")).split()
        found = words[1] if len(words) > 1 else None
    if kind == "table":
        if found in ("eval", "bench"):
            raise ValueError(f"{path} was written by pagtm {found}, not pagtm table; plot curves needs a table.json "
                             "(pagtm table --r 0.3,0.5,0.7)")
        if not any("_R@" in k for k in rows[0]):
            raise ValueError(f"{path} has no Recall columns; pass the table.json written by pagtm table")
        reduced = [r for r in rows if r["method"] != "none"]
        has_base = any(r["method"] == "none" for r in rows)
        if not reduced or (not has_base and len({r["r"] for r in reduced}) < 2):
            raise ValueError(f"{path} has a single point per method, no curve to draw; run pagtm table with the "
                             "baseline (--methods none,...) or several --r values")
    elif not all("gflops" in r and "paper_gmacs" in r for r in rows):
        raise ValueError(f"{path} has no FLOP counts; pass the bench.json written by pagtm bench")
    return data
