"""Where the time goes: torch.profiler breakdown of one forward per method (CPU).

    python benchmarks/profile_merging.py --model dinov2_vitb14 --batch-size 8 --out runs/profile.json
    python benchmarks/profile_merging.py --model dinov2_vits14 --bf16 --variants --out runs/profile_bf16.json
    python benchmarks/profile_merging.py --model dinov2_vits14 --bf16 --tokens-per-layer 1 --keep-freed-memory --delta

--tokens-per-layer 1 profiles the fixed price of the patched path (one token per block saves
almost nothing); --delta lists each op's self CPU time against the unreduced model's, most added
first (the mean of --repeats profiled forwards).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

import _timing
import pagtm


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="dinov2_vitb14")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--r", type=float, default=0.5)
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--out", default="runs/profile.json")
    ap.add_argument("--bf16", action="store_true", help="profile under torch.autocast bfloat16")
    ap.add_argument("--variants", action="store_true", help="also PAGTM without some terms (where the time goes)")
    ap.add_argument("--tokens-per-layer", type=int, default=None, help="remove this many tokens per block instead of --r")
    _timing.add_memory_flag(ap)
    ap.add_argument("--delta", action="store_true", help="per op: time against the unreduced model's, most added first")
    ap.add_argument("--repeats", type=int, default=3, help="profiled forwards per configuration (times averaged)")
    args = ap.parse_args()
    _timing.prepare(args)
    model = _timing.load_model(args.model)
    x = torch.randn(args.batch_size, 3, args.size, args.size)
    configs = {m: (m, {}) for m in ("none", "tome", "tofu", "pagtm")}
    if args.variants:
        configs.update({
            "pagtm feat": ("pagtm", {"use_pos": False, "use_att_penalty": False, "use_protection": False}),
            "pagtm feat+pos": ("pagtm", {"use_att_penalty": False, "use_protection": False}),
            "pagtm importance=cls": ("pagtm", {"importance": "cls"}),
        })
    report = {}
    per_op: dict[str, dict[str, tuple[float, int]]] = {}
    schedule = {"r": 0.0, "tokens_per_layer": args.tokens_per_layer} if args.tokens_per_layer else {"r": args.r}
    for method, (name, options) in configs.items():
        if name != "none":
            pagtm.apply(model, name, **schedule, **options)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            model.forward_features(x)  # warm-up
            sums: dict[str, list[float]] = {}
            for _ in range(args.repeats):
                with profile(activities=[ProfilerActivity.CPU]) as prof:
                    model.forward_features(x)
                for e in prof.key_averages():
                    acc = sums.setdefault(e.key, [0.0, e.count])
                    acc[0] += e.self_cpu_time_total / 1e3 / args.repeats
        pagtm.remove(model)
        per_op[method] = {k: (v[0], v[1]) for k, v in sums.items()}
        ops = sorted(per_op[method].items(), key=lambda kv: -kv[1][0])
        total = sum(ms for ms, _ in per_op[method].values())
        rows = [(k, ms, count) for k, (ms, count) in ops[: args.top]]
        report[method] = {"total_ms": total, "top": rows}
        print(f"\n{method} ({'tokens_per_layer=%d' % args.tokens_per_layer if args.tokens_per_layer else 'r=%g' % args.r}"
              f"{'' if name != 'none' else ', unreduced'}): {total:.0f} ms self CPU")
        for key, ms, count in rows:
            print(f"  {key:55s} {ms:8.1f} ms  {100 * ms / total:5.1f}%  x{count}")
    if args.delta:
        base = per_op["none"]
        for method, ops in per_op.items():
            if method == "none":
                continue
            added = sorted(set(ops) | set(base), key=lambda k: -(ops.get(k, (0, 0))[0] - base.get(k, (0, 0))[0]))
            total = sum(ms for ms, _ in ops.values()) - sum(ms for ms, _ in base.values())
            print(f"\n{method} against none: {total:+.0f} ms self CPU")
            report[method]["delta"] = []
            for k in added[: args.top]:
                d = ops.get(k, (0, 0))[0] - base.get(k, (0, 0))[0]
                report[method]["delta"].append((k, d))
                print(f"  {k:55s} {d:+8.1f} ms  (x{base.get(k, (0, 0))[1]} -> x{ops.get(k, (0, 0))[1]} calls)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
