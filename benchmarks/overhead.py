"""What merging costs when it saves nothing: every method removing one token per block (about the
unreduced cost), paired against the unreduced model, next to the same methods at real ratios.
A speed-up below 1 at one token per block is the fixed price of the patched path (the merge
step, proportional attention's mask, PAGTM's explicit attention) that the saved tokens must pay.

The first rows split off the price of the patched block forward itself: every block through
pagtm's block forward with nothing merged anywhere (m = 0, past the shortcut that otherwise runs
the model's own forward until the first merge), no side outputs, no bias; with ``plain=sdpa``
the attention is the unpatched model's SDPA, so what is left is the Python and dispatch of the
patched path, and with the default kernels the explicit attention's gain comes in.

    python benchmarks/overhead.py --bf16 --keep-freed-memory --out runs/overhead_bf16
    python benchmarks/overhead.py --batch-size 1 --repeats 60 --rs 0.5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

import _timing
import pagtm
from pagtm.bench.report import environment, machine_label
from pagtm.bench.throughput import time_callables


def through_every_block(model: torch.nn.Module) -> None:
    """Every block of the patched ``model`` runs pagtm's block forward, as if a merge had happened
    before it, instead of the model's own forward until the first merge (it merges nothing at r = 0)."""
    ctx = pagtm.context(model)
    begin = ctx.begin

    def merged_begin(x):
        state = begin(x)
        state.merged = True
        return state

    ctx.begin = merged_begin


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
    load = _timing.uptime()
    model = _timing.load_model(args.model)
    x = torch.randn(args.batch_size, 3, args.size, args.size)
    configs: dict[str, tuple[str, dict] | None] = {"none": None}
    first = args.methods.split(",")[0]
    every_block = set()  # labels whose blocks all run the patched forward, nothing merged, no bias, no side outputs
    for plain, kernels in (("sdpa", {"plain": "sdpa"}), ("auto", "auto")):
        label = f"patched block forward, nothing merged, plain={plain}"
        configs[label] = (first, {"r": 0.0, "prop_attn": False, "kernels": kernels})
        every_block.add(label)
    for m in args.methods.split(","):
        configs[f"{m}, 1 token per block"] = (m, {"r": 0.0, "tokens_per_layer": 1})
        if m == "pagtm":
            configs["pagtm importance=cls, 1 token per block"] = (m, {"r": 0.0, "tokens_per_layer": 1, "importance": "cls"})
        for r in args.rs.split(","):
            configs[f"{m}, r = {r}"] = (m, {"r": float(r)})

    def prepare(label, cfg):
        def run():
            pagtm.remove(model)
            if cfg is not None:
                method, opts = cfg
                pagtm.apply(model, method, **opts)
                if label in every_block:
                    through_every_block(model)
        return run

    def forward():
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            model.forward_features(x)

    timings, _ = time_callables({k: forward for k in configs}, args.batch_size, repeats=args.repeats,
                                prepare={k: prepare(k, c) for k, c in configs.items()}, baseline="none")
    pagtm.remove(model)
    precision = "bf16 autocast" if args.bf16 else "fp32"
    env = environment()
    lines = [f"{args.model}, {args.size}x{args.size}, batch {args.batch_size}, {precision}, malloc: {malloc}, "
             f"{machine_label(env)}, {env['threads']} threads, torch {env['torch']}, {args.repeats} paired repeats; "
             f"{load}", "", "| Configuration | Latency ms, median | Speed-up, paired | its 95% interval |",
             "|---|---|---|---|"]
    rows = []
    for label, t in timings.items():
        sp, ci = t.speedup_adjacent, t.speedup_interval()
        rows.append({"label": label, "latency_ms": 1000 * t.median, "speedup_paired": sp, "interval_95": ci,
                     "ratios": t.ratios_adjacent})
        lines.append(f"| {label} | {1000 * t.median:.1f} | {'-' if sp is None else f'x{sp:.3f}'} | "
                     f"{'-' if ci is None else f'{ci[0]:.3f}-{ci[1]:.3f}'} |")
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "overhead.md").write_text(text + "\n")
    (out / "overhead.json").write_text(json.dumps({"command": "python benchmarks/overhead.py " + " ".join(sys.argv[1:]),
                                                   "env": env, "uptime": load, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
