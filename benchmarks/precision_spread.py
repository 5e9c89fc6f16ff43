"""How far a Table I cell moves when only the rounding changes: each method run in float32 (the
kernels users run, ``auto``) and in float64 (the plain torch ops) on the same images, on one CPU.

Merge decisions are discrete: a near-tie in float32 can go the other way than in float64, and a
different merge changes the tokens every later block sees. Printed and written to JSON (labelled
with the machine): per method, the share of merge groups identical in both precisions after the
last block (over ``--images`` images), and every Recall@1 cell in both precisions with the
difference.

    python benchmarks/precision_spread.py --data gardens-point --r 0.5 --out runs/precision_spread

float64 runs 2-4x slower than float32 on a CPU: GardensPoint's 400 images at 322 px with six rows
take about 25 min on a 2-core EPYC.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

import pagtm
from pagtm.bench.report import environment, machine_label
from pagtm.vpr.datasets import open_dataset
from pagtm.vpr.download import resolve
from pagtm.vpr.evaluate import Evaluator, Setup, table


def merge_groups(model: torch.nn.Module, images: torch.Tensor) -> list[set[frozenset[int]]]:
    """Per image, the patches of each final token (the partition the merges made)."""
    model.forward_features(images)
    assign = pagtm.last_state(model).assign  # [B, N]: the final token of each patch
    out = []
    for row in assign.tolist():
        groups: dict[int, set[int]] = {}
        for patch, token in enumerate(row):
            groups.setdefault(token, set()).add(patch)
        out.append({frozenset(g) for g in groups.values()})
    return out


def identical_groups(a: list[set[frozenset[int]]], b: list[set[frozenset[int]]]) -> float:
    """Share of b's groups that a has too, over all images."""
    return sum(len(x & y) for x, y in zip(a, b)) / sum(len(y) for y in b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="gardens-point")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--r", type=float, default=0.5)
    ap.add_argument("--methods", default="none,tome,tofu,pagtm,pitome,topk")
    ap.add_argument("--agg", default="cls,gem,vlad")
    ap.add_argument("--images", type=int, default=16, help="images whose merge groups are compared")
    ap.add_argument("--limit", type=int, default=None, help="only the first N queries and database images")
    ap.add_argument("--out", default="runs/precision_spread")
    args = ap.parse_args()
    methods, aggs = args.methods.split(","), args.agg.split(",")
    ds = open_dataset(resolve(args.data)).subset(args.limit)
    m32 = pagtm.models.load("dinov2_vits14").eval()
    m64 = pagtm.models.load("dinov2_vits14").eval().double()
    env = environment()
    print(f"{ds.name}: {len(ds.queries)} queries; {machine_label(env)}; r = {args.r:g}, {args.size} px")

    imgs = torch.stack([pagtm.models.preprocess(p, size=args.size) for p in ds.queries[: args.images]])
    groups = {}
    with torch.inference_mode():
        for m in [x for x in methods if x != "none"]:
            with pagtm.patched(m32, m, args.r), pagtm.patched(m64, m, args.r, kernels="torch"):
                groups[m] = 100 * identical_groups(merge_groups(m32, imgs), merge_groups(m64, imgs.double()))

    rows = {}
    for label, model, kernels in (("fp32", m32, None), ("fp64", m64, "torch")):
        start = time.perf_counter()
        ev = Evaluator(model, ds, Setup(aggregators=aggs, image_size=args.size, cache_dir=None, kernels=kernels,
                                        dtype=label))
        rows[label] = {(x.label or x.method): {a: x.recalls[a][1] for a in aggs}
                       for x in table(ev, methods, [args.r])}
        print(f"{label}: {time.perf_counter() - start:.0f} s")

    lines = [f"Float32 against float64 on {machine_label(env)} ({ds.name}, {len(ds.queries)} queries, r = {args.r:g}, "
             f"{args.size} px)", "",
             "| row | identical merge groups % | " + " | ".join(f"{a.upper()} R@1 fp32 / fp64 (diff)" for a in aggs)
             + " |", "|---|---|" + "---|" * len(aggs)]
    cells = []
    for row, rec in rows["fp32"].items():
        method = row if row != "baseline" else "none"
        same = f"{groups[method]:.1f}" if method in groups else "-"
        diffs = [rec[a] - rows["fp64"][row][a] for a in aggs]
        cells += diffs if method != "none" else []
        lines.append(f"| {row} | {same} | " + " | ".join(
            f"{rec[a]:.1f} / {rows['fp64'][row][a]:.1f} ({d:+.1f})" for a, d in zip(aggs, diffs)) + " |")
    moved = sum(abs(d) > 1e-9 for d in cells)
    lines += ["", f"{moved} of {len(cells)} reduction cells differ; the largest difference is "
              f"{max((abs(d) for d in cells), default=0):.1f} points."]
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "precision_spread.md").write_text(text + "\n")
    (out / "precision_spread.json").write_text(json.dumps(
        {"env": env, "dataset": ds.name, "queries": len(ds.queries), "r": args.r, "size": args.size,
         "identical_groups_pct": groups, "recall_at_1": rows}, indent=1))
    print(f"wrote {out}/precision_spread.md, .json")


if __name__ == "__main__":
    main()
