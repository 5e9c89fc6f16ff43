"""One frame at a time: batch-1 (and batch-8) latency of the merging methods against the
unreduced model and the unreduced model at the input size of equal FLOPs, under each schedule
(every block, the paper's; stages: 3 merge steps of the same FLOPs), with the merge step in
pagtm's C++ kernels (``--kernels torch,auto`` also in torch ops), cold (first forward at the
size) and warm, paired ratios; ``--tome-no-bias`` adds ToMe without proportional attention (its
published default is with it), ``--dtype bf16`` runs under bf16 autocast (CPUs with AMX or
AVX512-BF16).

    python benchmarks/batch1.py --batch-sizes 1,8 --rs 0.5 --out runs/batch1.json
    python benchmarks/batch1.py --model dinov2_vitb14 --dtype bf16 --tome-no-bias --out runs/batch1_b16.json
    python benchmarks/batch1.py --dtype bf16 --batch-sizes 1 --schedules stages --pair-with equal-flops --repeats 100

``--pair-with equal-flops`` pairs every row with the unreduced model at the input of equal FLOPs
instead (one r only): the speed-up column is then the row against that smaller input, timed
right before it, which decides "as fast as the smaller input" more tightly than two ratios to the
full input.

Every configuration is patched once on its own copy of the model; each repeat times them back to
back (after the unreduced model, for the paired ratio) after a warm-up that covers every token
count. Speed-ups are medians of per-repeat ratios, with the distribution-free 95% interval of
that median (from the order statistics of the ratios); "ideal" is the FLOP ratio.
"""

from __future__ import annotations

import argparse
import copy
import sys

import numpy as np
import torch

import _timing
import pagtm
from pagtm.bench.flops import count_flops
from pagtm.bench.report import environment, machine_label
from pagtm.bench.throughput import time_callables
from pagtm.bench.flops import equal_flops_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="dinov2_vits14")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--batch-sizes", default="1,8")
    ap.add_argument("--rs", default="0.5")
    ap.add_argument("--methods", default="tome,pagtm")
    ap.add_argument("--repeats", type=int, default=12)
    ap.add_argument("--schedules", default="blocks,stages", help="blocks (every block), stages, or both")
    ap.add_argument("--kernels", default="auto", help="auto (pagtm's fast paths), torch (the plain ops), or both")
    ap.add_argument("--dtype", default="fp32", choices=("fp32", "bf16"), help="bf16: under torch.autocast")
    ap.add_argument("--tome-no-bias", action="store_true",
                    help="also ToMe without proportional attention (prop_attn=False), each schedule")
    ap.add_argument("--pair-with", default="none", choices=("none", "equal-flops"),
                    help="the row each timing is paired with: the unreduced model at --size, or at the equal-FLOPs input")
    ap.add_argument("--out", default="runs/batch1.json")
    _timing.add_memory_flag(ap)
    args = ap.parse_args()
    if args.pair_with == "equal-flops" and "," in args.rs:
        ap.error("--pair-with equal-flops takes one r (each r has its own equal-FLOPs input)")
    malloc = _timing.prepare(args)
    from pagtm.bench.run import load_model

    base = load_model(args.model).eval()
    env = environment()
    load = _timing.uptime()
    amp = torch.bfloat16 if args.dtype == "bf16" else None
    print(f"{args.model}, {args.size}x{args.size}, {args.dtype} eager, malloc: {malloc}, {machine_label(env)}, "
          f"{env['threads']} threads, torch {env['torch']}; {load}")
    full = count_flops(base, torch.zeros(1, 3, args.size, args.size)).gflops()
    out = {"env": env, "uptime": load, "model": args.model, "size": args.size, "allocator": malloc,
           "dtype": args.dtype, "schedules": args.schedules, "kernels": args.kernels, "paired_with": args.pair_with,
           "command": " ".join(sys.argv),
           "tables": []}
    for batch in [int(b) for b in args.batch_sizes.split(",")]:
        models, sizes, ideal = {"none": base}, {"none": args.size}, {"none": 1.0}
        rows_asked = [(m, {}) for m in args.methods.split(",")]
        if args.tome_no_bias:
            rows_asked.append(("tome", {"prop_attn": False}))
        for r in [float(v) for v in args.rs.split(",")]:
            for schedule in args.schedules.split(","):
                sched = {} if schedule == "blocks" else {"schedule": schedule}
                for method, opts in rows_asked:
                    for kernels in args.kernels.split(","):
                        extra = "".join(f" {k}={v}" for k, v in opts.items())
                        label = f"{method}@{r:g} {schedule}{extra} kernels={kernels}"
                        m = copy.deepcopy(base)
                        pagtm.apply(m, method, r=r, kernels=kernels, **opts, **sched)
                        g = count_flops(m, torch.zeros(1, 3, args.size, args.size)).gflops()
                        models[label], sizes[label], ideal[label] = m, args.size, full / g
            side = equal_flops_size(base, args.size, rows_asked[0][0], r)
            label = f"none@{side}px (equal FLOPs to r={r:g})"
            models[label], sizes[label] = base, side
            equal_label = label
            ideal[label] = full / count_flops(base, torch.zeros(1, 3, side, side)).gflops()
        images = {s: torch.randn(batch, 3, s, s) for s in set(sizes.values())}
        with torch.inference_mode(), torch.autocast("cpu", dtype=amp or torch.bfloat16, enabled=amp is not None):
            runners = {k: (lambda m=m, x=images[sizes[k]]: m.forward_features(x)) for k, m in models.items()}
            paired = "none" if args.pair_with == "none" else equal_label  # the (one) equal-FLOPs row
            timings, cold = time_callables(runners, batch, args.repeats, warmup=3, baseline=paired)
        rows = []
        against = "" if paired == "none" else f" against {paired}"
        print(f"\nbatch {batch}\n\n| configuration | ideal (FLOPs) | first forward ms | p50 ms | p90 ms | p99 ms "
              f"| speed-up{against}, paired | its 95% interval | share of ideal gain | page faults per forward |\n"
              "|---|---|---|---|---|---|---|---|---|---|")
        for label, t in timings.items():
            p50, p90, p99 = (1000 * float(v) for v in np.percentile(t.seconds, [50, 90, 99]))
            sp = t.speedup_adjacent or 1.0
            ci = t.speedup_interval() if label != paired else None
            share = _timing.share_of_ideal(sp, ideal[label]) if paired == "none" else None
            faults = float(np.median(t.page_faults)) if t.page_faults else None  # minor faults, whole process
            rows.append({"label": label, "ideal": ideal[label], "cold_ms": 1000 * cold[label], "p50_ms": p50,
                         "p90_ms": p90, "p99_ms": p99, "speedup_paired": sp,
                         "speedup_interval_95": ci, "ratios_paired": t.ratios_adjacent, "share_of_ideal": share,
                         "page_faults_per_forward": faults})
            shown = ["-" if share is None else f"{share:.0%}", "-" if faults is None else f"{faults:.0f}"]
            print(f"| {label} | x{ideal[label]:.3f} | {1000 * cold[label]:.0f} | {p50:.1f} | {p90:.1f} | {p99:.1f} | "
                  f"x{sp:.3f} | {'-' if ci is None else f'{ci[0]:.3f}-{ci[1]:.3f}'} | {' | '.join(shown)} |")
        out["tables"].append({"batch": batch, "rows": rows})
    _timing.write_json(args.out, out)


if __name__ == "__main__":
    main()
