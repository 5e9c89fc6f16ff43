"""pagtm's ToMe against facebookresearch/ToMe's own merge code, run the same way.

    git clone https://github.com/facebookresearch/ToMe /path/to/ToMe
    python benchmarks/tome_reference.py --tome-repo /path/to/ToMe --out runs/tome_reference.json

ToMe's ``tome/merge.py`` (``bipartite_soft_matching`` and ``merge_wavg``) is loaded from the
checkout you name, at run time (nothing of it is copied into pagtm; its package ``__init__``
imports timm, so only that file is loaded). Its timm patch's block is rebuilt here around the
same DINOv2 blocks: the attention it computes (explicit softmax of q k^T * scale + log(size),
the head-averaged keys as the metric), ToMe's matching and size-weighted merge between the
attention residual and the MLP, r tokens a block. Rows, all paired against the unreduced model
in one interleaved run, batch 1 and batch 8: the unreduced ViT, ToMe's code, pagtm's ToMe at its
published defaults (proportional attention, size-weighted, ToMe's token order) and without the
proportional attention, and pagtm's ToMe under the stage schedule. "vs ToMe's code" is the
paired ratio of ToMe's code's latency to the row's.
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import statistics
import sys
from pathlib import Path
from types import MethodType

import torch

import _timing
import pagtm
from pagtm.bench.flops import count_flops
from pagtm.bench.report import environment, machine_label
from pagtm.bench.throughput import median_interval_or_none, time_callables


def load_tome_merge(repo: Path):
    """``tome/merge.py`` of a facebookresearch/ToMe checkout as a module (its package imports timm)."""
    path = Path(repo) / "tome" / "merge.py"
    if not path.is_file():
        raise SystemExit(f"--tome-repo {repo}: no tome/merge.py there; clone facebookresearch/ToMe and name its folder")
    spec = importlib.util.spec_from_file_location("tome_merge_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def patch_with_reference(model: torch.nn.Module, merge_mod, per_block: list[int]) -> torch.nn.Module:
    """pagtm's ViT with every block running ToMe's own merge functions (the block of ToMe's timm
    patch, written here for pagtm's block modules): x: [B, 1 + N, C]."""
    info = {"size": None}

    def block_forward(blk, x, layer: int):
        attn = blk.attn
        B, N, C = x.shape
        h = attn.num_heads
        qkv = attn.qkv(blk.norm1(x)).reshape(B, N, 3, h, C // h).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        logits = (q @ k.transpose(-2, -1)) * (C // h) ** -0.5
        if info["size"] is not None:  # proportional attention, as ToMe's attention computes it
            logits = logits + info["size"].log()[:, None, None, :, 0]
        out = (logits.softmax(dim=-1) @ v).transpose(1, 2).reshape(B, N, C)
        x = x + blk.ls1(attn.proj(out))
        r = per_block[layer]
        if r > 0:
            merge, _ = merge_mod.bipartite_soft_matching(k.mean(1), r, class_token=True)
            x, info["size"] = merge_mod.merge_wavg(merge, x, info["size"])
        return x + blk.ls2(blk.mlp(blk.norm2(x)))

    def first(blk, x):
        info["size"] = None
        return block_forward(blk, x, 0)

    for i, blk in enumerate(model.blocks):
        blk.forward = MethodType(first if i == 0 else (lambda b, x, i=i: block_forward(b, x, i)), blk)
    return model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tome-repo", required=True, help="a local checkout of facebookresearch/ToMe")
    ap.add_argument("--model", default="dinov2_vits14")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--r", type=float, default=0.5)
    ap.add_argument("--batch-sizes", default="1,8")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--dtype", default="fp32", choices=("fp32", "bf16"), help="bf16: under torch.autocast")
    ap.add_argument("--out", default="runs/tome_reference.json")
    _timing.add_memory_flag(ap)
    args = ap.parse_args()
    merge_mod = load_tome_merge(Path(args.tome_repo))
    malloc = _timing.prepare(args)
    base = _timing.load_model(args.model).eval()
    n = (args.size // 14) ** 2
    per_block = pagtm.merging.check_feasible(pagtm.MergeConfig("tome", args.r), n, len(base.blocks))
    models = {"none": base,
              "ToMe's code": patch_with_reference(copy.deepcopy(base), merge_mod, per_block)}
    for label, opts in (("pagtm ToMe", {}), ("pagtm ToMe, no proportional attention", {"prop_attn": False}),
                        ("pagtm ToMe, stages", {"schedule": "stages"})):
        models[label] = pagtm.apply(copy.deepcopy(base), "tome", args.r, **opts)
    x1 = torch.randn(1, 3, args.size, args.size)
    with torch.inference_mode():  # the reference merges what pagtm's ToMe merges (same rule, same keys)
        ref = models["ToMe's code"].forward_features(x1)["x_norm_clstoken"]
        ours = models["pagtm ToMe"].forward_features(x1)["x_norm_clstoken"]
    agree = torch.nn.functional.cosine_similarity(ref, ours).item()
    full = count_flops(base, x1).gflops()
    ideal = {k: full / count_flops(m, x1).gflops() for k, m in models.items() if k != "ToMe's code"}
    ideal["ToMe's code"] = ideal["pagtm ToMe"]
    env = environment()
    load = _timing.uptime()
    amp = torch.bfloat16 if args.dtype == "bf16" else None
    print(f"{args.model}, {args.size}x{args.size}, r = {args.r:g}, {args.dtype} eager, malloc: {malloc}, "
          f"{machine_label(env)}, {env['threads']} threads, torch {env['torch']}; {load}\n"
          f"ToMe's code from {args.tome_repo}; its CLS descriptor against pagtm ToMe's: cosine {agree:.6f}")
    out = {"env": env, "uptime": load, "command": " ".join(sys.argv), "model": args.model, "size": args.size,
           "r": args.r, "dtype": args.dtype, "cosine_vs_reference": agree, "tables": []}
    for batch in [int(b) for b in args.batch_sizes.split(",")]:
        x = torch.randn(batch, 3, args.size, args.size)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp is not None):
            runners = {k: (lambda m=m: m.forward_features(x)) for k, m in models.items()}
            timings, _ = time_callables(runners, batch, args.repeats, warmup=3, baseline="none")
        ref_t = timings["ToMe's code"].seconds
        rows = []
        print(f"\nbatch {batch}\n\n| row | ideal (FLOPs) | p50 ms | speed-up, paired | share of ideal | vs ToMe's code "
              "| its 95% interval |\n|---|---|---|---|---|---|---|")
        for label, t in timings.items():
            sp = t.speedup_adjacent or 1.0
            share = _timing.share_of_ideal(sp, ideal[label])
            ratios = [a / b for a, b in zip(ref_t, t.seconds)]
            vs = statistics.median(ratios)
            ci = median_interval_or_none(ratios) if label != "ToMe's code" else None
            rows.append({"label": label, "ideal": ideal[label], "p50_ms": 1000 * t.median, "speedup_paired": sp,
                         "share_of_ideal": share, "vs_reference": vs, "vs_reference_interval_95": ci})
            print(f"| {label} | x{ideal[label]:.3f} | {1000 * t.median:.1f} | x{sp:.3f} | "
                  f"{'-' if share is None else f'{share:.0%}'} | x{vs:.3f} | "
                  f"{'-' if ci is None else f'{ci[0]:.3f}-{ci[1]:.3f}'} |")
        out["tables"].append({"batch": batch, "rows": rows})
    _timing.write_json(args.out, out)


if __name__ == "__main__":
    main()
