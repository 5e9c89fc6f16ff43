"""bf16 activations, key-cosine methods: how close their merges stay to float32's when the pair
scores are computed in float32 (pagtm's choice) or in bf16 (what ToMe's code computes under
autocast, and pagtm before 0.21).

    python benchmarks/score_precision.py --images 32 --out runs/score_precision.json

On the first ``--images`` queries of ``--data`` at ``--size``: each method at r under float32, then
under bf16 autocast with float32 scores and with bf16 scores (``pagtm.merging.base.score_dtype``
set to the keys' dtype for that run; the torch ops, which is what ran in bf16 before). Printed per
method: the share of the float32 run's merge groups the bf16 run has too (after the last block),
and the mean cosine between the bf16 and float32 CLS descriptors.
"""

from __future__ import annotations

import argparse
from contextlib import contextmanager

import torch

import pagtm
import pagtm.merging.base as base
import _timing
from _timing import write_json
from pagtm.bench.report import environment, machine_label
from precision_spread import identical_groups, merge_groups
from pagtm.vpr.datasets import open_dataset
from pagtm.vpr.download import resolve


@contextmanager
def bf16_scores():
    """The pair scores in the keys' own dtype (bf16 under autocast) for the duration."""
    real = base.score_dtype
    base.score_dtype = lambda keys: keys.dtype
    try:
        yield
    finally:
        base.score_dtype = real


def run(model, method: str, r: float, imgs: torch.Tensor, bf16: bool, kernels: str):
    with pagtm.patched(model, method, r, kernels=kernels), torch.inference_mode():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            groups = merge_groups(model, imgs)
            cls = model.forward_features(imgs)["x_norm_clstoken"].float()
    return groups, torch.nn.functional.normalize(cls, dim=-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="gardens-point")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--r", type=float, default=0.5)
    ap.add_argument("--methods", default="tome,tofu")
    ap.add_argument("--images", type=int, default=32)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    ds = open_dataset(resolve(args.data))
    model = pagtm.models.load("dinov2_vits14").eval()
    imgs = torch.stack([pagtm.models.preprocess(p, size=args.size) for p in ds.queries[: args.images]])
    env = environment()
    print(f"{ds.name}: first {len(imgs)} queries, {args.size} px, r = {args.r:g}; {machine_label(env)}\n")
    print("| method | bf16 scores in | merge groups as in float32 | CLS cosine to float32 |\n|---|---|---|---|")
    rows = []
    for method in args.methods.split(","):
        ref_groups, ref_cls = run(model, method, args.r, imgs, False, "auto")
        for label in ("float32", "bf16"):
            if label == "bf16":
                with bf16_scores():
                    groups, cls = run(model, method, args.r, imgs, True, "torch")
            else:
                groups, cls = run(model, method, args.r, imgs, True, "auto")
            same = 100 * identical_groups(groups, ref_groups)
            cos = float((cls * ref_cls).sum(-1).mean())
            rows.append({"method": method, "scores": label, "groups_as_fp32_pct": same, "cls_cosine": cos})
            print(f"| {method} | {label} | {same:.1f}% | {cos:.5f} |")
    if args.out:
        write_json(args.out, {"benchmark": "score_precision", "data": ds.name, "images": len(imgs), "size": args.size,
                              "r": args.r, "env": env, "rows": rows,
                              "uptime": _timing.uptime()})


if __name__ == "__main__":
    main()
