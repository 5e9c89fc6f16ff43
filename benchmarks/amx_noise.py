"""How steady this CPU is: one matmul of a ViT-S MLP's shape ([4096, 384] x [384, 1536], i.e.
batch 8 x ~512 tokens) timed many times in a row, fp32 and bf16 (AMX), with the steal time the
kernel reports over the same interval. A wide min-max at zero steal means the cores' matrix
units are shared with other tenants, and single timings cannot be trusted.

    python benchmarks/amx_noise.py --out runs/amx_noise.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch


def _steal_ticks() -> int | None:
    try:
        with open("/proc/stat") as f:
            return int(f.readline().split()[8])
    except (OSError, IndexError, ValueError):
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--out", default="runs/amx_noise.json")
    args = ap.parse_args()
    a, w = torch.randn(4096, 384), torch.randn(1536, 384)
    rows = []
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        x, y = a.to(dtype), w.to(dtype)
        for _ in range(10):
            torch.nn.functional.linear(x, y)
        steal0, ms = _steal_ticks(), []
        for _ in range(args.calls):
            start = time.perf_counter()
            torch.nn.functional.linear(x, y)
            ms.append(1000 * (time.perf_counter() - start))
        steal1 = _steal_ticks()
        q = statistics.quantiles(ms, n=10)
        rows.append({"dtype": name, "calls": args.calls, "min_ms": min(ms), "p10_ms": q[0], "median_ms": statistics.median(ms),
                     "p90_ms": q[-1], "max_ms": max(ms),
                     "steal_ticks": None if steal0 is None else steal1 - steal0})
        r = rows[-1]
        print(f"{name}: min {r['min_ms']:.2f}  p10 {r['p10_ms']:.2f}  median {r['median_ms']:.2f}  p90 {r['p90_ms']:.2f}  "
              f"max {r['max_ms']:.2f} ms; steal ticks {r['steal_ticks']}", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"command": "python benchmarks/amx_noise.py " + f"--calls {args.calls} --out {args.out}",
                                          "torch": torch.__version__, "threads": torch.get_num_threads(), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
