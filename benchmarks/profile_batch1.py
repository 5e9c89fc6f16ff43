"""Where a batch-1 frame's time goes: paired speed-ups of the merging methods against the
unreduced model at the full and at the equal-FLOPs input, and a torch.profiler table of the ops
of each (self time per op, summed over the profiled forwards).

    python benchmarks/profile_batch1.py --repeats 10 --out runs/profile_batch1.json

Top-K's step is a CLS-attention row and a top-k, so the gap between it and the equal-FLOPs input
is what the merged blocks cost beyond their FLOPs without any matching.
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
from pathlib import Path

import torch

import pagtm
from pagtm.bench.report import environment, machine_label
from pagtm.bench.run import load_model
from pagtm.bench.throughput import time_callables
from pagtm.vpr.evaluate import equal_flops_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="dinov2_vits14")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--r", type=float, default=0.5)
    ap.add_argument("--methods", default="tome,pagtm,topk")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--profiled", type=int, default=5, help="forwards under torch.profiler per configuration")
    ap.add_argument("--top", type=int, default=12, help="ops listed per configuration")
    ap.add_argument("--out", default="runs/profile_batch1.json")
    args = ap.parse_args()

    base = load_model(args.model).eval()
    env = environment()
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    side = equal_flops_size(base, args.size, args.methods.split(",")[0], args.r)
    g = torch.Generator().manual_seed(0)
    full, small = torch.randn(1, 3, args.size, args.size, generator=g), torch.randn(1, 3, side, side, generator=g)
    configs = {"unreduced": (base, full), f"unreduced {side}px": (base, small)}
    for method in args.methods.split(","):
        m = copy.deepcopy(base)
        pagtm.apply(m, method, r=args.r)
        configs[f"{method} r={args.r:g}"] = (m, full)

    def forward(m, x):
        def run():
            with torch.inference_mode():
                return m.forward_features(x)
        return run

    runners = {label: forward(m, x) for label, (m, x) in configs.items()}
    timings, cold = time_callables(runners, 1, args.repeats, warmup=3, baseline="unreduced")
    print(f"{args.model}, batch 1, fp32 eager, {machine_label(env)}, {env['threads']} threads, torch {env['torch']}; "
          f"{load}\n")
    print("| configuration | p50 ms | speed-up, paired |\n|---|---|---|")
    rows = []
    for label, t in timings.items():
        sp = t.speedup_adjacent or 1.0
        rows.append({"label": label, "p50_ms": 1000 * t.median, "speedup_paired": sp, "cold_ms": 1000 * cold[label]})
        print(f"| {label} | {1000 * t.median:.1f} | x{sp:.3f} |")
    from torch.profiler import ProfilerActivity, profile

    ops = {}
    for label, run in runners.items():
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(args.profiled):
                run()
        events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
        total = sum(e.self_cpu_time_total for e in events)
        ops[label] = [{"op": e.key, "self_ms_per_forward": e.self_cpu_time_total / 1000 / args.profiled,
                       "share": e.self_cpu_time_total / total, "calls_per_forward": e.count / args.profiled}
                      for e in events[:args.top]]
        print(f"\n{label}: self time per forward, top {args.top} ops (profiler overhead included)\n")
        print("| op | ms | share | calls |\n|---|---|---|---|")
        for o in ops[label]:
            print(f"| {o['op']} | {o['self_ms_per_forward']:.2f} | {100 * o['share']:.1f}% | {o['calls_per_forward']:.0f} |")
    out = {"env": env, "uptime": load, "command": " ".join(sys.argv), "model": args.model, "size": args.size,
           "r": args.r, "equal_flops_size": side, "rows": rows, "ops": ops}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
