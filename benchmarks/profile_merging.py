"""Where the time goes: torch.profiler breakdown of one forward per method (CPU).

    python benchmarks/profile_merging.py --model dinov2_vitb14 --batch-size 8 --out runs/profile.json
    python benchmarks/profile_merging.py --model dinov2_vits14 --bf16 --variants --out runs/profile_bf16.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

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
    args = ap.parse_args()
    model = pagtm.models.create_model(args.model)
    x = torch.randn(args.batch_size, 3, args.size, args.size)
    configs = {m: (m, {}) for m in ("none", "tome", "tofu", "pagtm")}
    if args.variants:
        configs.update({
            "pagtm feat": ("pagtm", {"use_pos": False, "use_att_penalty": False, "use_protection": False}),
            "pagtm feat+pos": ("pagtm", {"use_att_penalty": False, "use_protection": False}),
            "pagtm importance=cls": ("pagtm", {"importance": "cls"}),
        })
    report = {}
    for method, (name, options) in configs.items():
        if name != "none":
            pagtm.apply(model, name, r=args.r, **options)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            model.forward_features(x)  # warm-up
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                model.forward_features(x)
        pagtm.remove(model)
        ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
        total = sum(e.self_cpu_time_total for e in ops)
        rows = [(e.key, e.self_cpu_time_total / 1e3, e.count) for e in ops[: args.top]]
        report[method] = {"total_ms": total / 1e3, "top": rows}
        print(f"\n{method} (r={args.r if method != 'none' else 0}): {total / 1e3:.0f} ms self CPU")
        for key, ms, count in rows:
            print(f"  {key:55s} {ms:8.1f} ms  {100 * ms * 1e3 / total:5.1f}%  x{count}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
