"""What merging costs when it saves nothing: every method removing one token per block (about the
unreduced cost), paired against the unreduced model, next to the same methods at real ratios.
A speed-up below 1 at one token per block is the fixed price of the patched path (the merge
step, proportional attention's mask, PAGTM's explicit attention) that the saved tokens must pay.

    python benchmarks/overhead.py --bf16 --keep-freed-memory --out runs/overhead_bf16
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

import _timing
import pagtm
from pagtm.bench.throughput import time_callables


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="dinov2_vits14")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--methods", default="tome,pagtm")
    ap.add_argument("--rs", default="0.3,0.5")
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    _timing.add_memory_flag(ap)
    ap.add_argument("--out", default="runs/overhead")
    args = ap.parse_args()
    malloc = _timing.prepare(args)
    model = _timing.load_model(args.model)
    x = torch.randn(args.batch_size, 3, args.size, args.size)
    configs: dict[str, tuple[str, dict] | None] = {"none": None}
    for m in args.methods.split(","):
        configs[f"{m}, 1 token per block"] = (m, {"r": 0.0, "tokens_per_layer": 1})
        if m == "pagtm":
            configs["pagtm importance=cls, 1 token per block"] = (m, {"r": 0.0, "tokens_per_layer": 1, "importance": "cls"})
        for r in args.rs.split(","):
            configs[f"{m}, r = {r}"] = (m, {"r": float(r)})

    def prepare(cfg):
        def run():
            pagtm.remove(model)
            if cfg is not None:
                method, opts = cfg
                pagtm.apply(model, method, **opts)
        return run

    def forward():
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            model.forward_features(x)

    timings, _ = time_callables({k: forward for k in configs}, args.batch_size, repeats=args.repeats,
                                prepare={k: prepare(c) for k, c in configs.items()}, baseline="none")
    pagtm.remove(model)
    precision = "bf16 autocast" if args.bf16 else "fp32"
    lines = [f"{args.model}, {args.size}x{args.size}, batch {args.batch_size}, {precision}, malloc: {malloc}, "
             f"{args.repeats} paired repeats", "", "| Configuration | Latency ms, median | Speed-up, paired |", "|---|---|---|"]
    rows = []
    for label, t in timings.items():
        sp = t.speedup_adjacent
        rows.append({"label": label, "latency_ms": 1000 * t.median, "speedup_paired": sp})
        lines.append(f"| {label} | {1000 * t.median:.0f} | {'-' if sp is None else f'x{sp:.3f}'} |")
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "overhead.md").write_text(text + "\n")
    (out / "overhead.json").write_text(json.dumps({"command": "python benchmarks/overhead.py " + " ".join(sys.argv[1:]),
                                                   "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
