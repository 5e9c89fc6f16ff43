"""Assemble docs/reports/efficiency.md from benchmark outputs (numbers copied, never typed):
runs/table3 (benchmarks/table3.py), runs/bench_* (pagtm bench --memory), runs/profile.json
(benchmarks/profile_merging.py) and the prose in docs/reports/efficiency_notes.md.

    python benchmarks/efficiency_page.py --out docs/reports/efficiency.md
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from _page import write_page


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--table3", default="runs/table3")
    ap.add_argument("--bench", nargs="*", default=["runs/bench_vits", "runs/bench_vitb"])
    ap.add_argument("--profile", default="runs/profile.json")
    ap.add_argument("--gpu", default="runs/gpu", help="output of benchmarks/gpu_table3.sh, if any")
    ap.add_argument("--notes", default="docs/reports/efficiency_notes.md")
    ap.add_argument("--out", default="docs/reports/efficiency.md")
    args = ap.parse_args()
    parts = ["# Efficiency (Table III)\n"]
    t3 = Path(args.table3)
    if (t3 / "table3.json").is_file():
        meta = json.loads((t3 / "table3.json").read_text())
        a = meta["args"]
        cmd = (f"python benchmarks/table3.py --repeats {a['repeats']} --batch-size {a['batch_size']}"
               + (" --cls-importance" if a.get("cls_importance") else "") + f" --out {a['out']}")
        parts.append(f"Made by `{cmd}` on this machine (2 CPU cores, torch {meta['env']['torch']}). Every repeat "
                     "times each configuration once, back to back; *Speed-up, paired* is the median over repeats "
                     "of (latency without reduction) / (latency with it), *Gain / ideal gain* compares that gain "
                     "with the one the full FLOP ratio promises, and *vs ToMe* is the paired throughput relative "
                     "to ToMe at the same r. Latencies are per batch of "
                     f"{a['batch_size']} images at {a['size']}x{a['size']}.\n")
        parts.append((t3 / "table3.md").read_text())
    for b in args.bench:
        js = Path(b) / "bench.json"
        if js.is_file():
            meta = json.loads(js.read_text())
            mem = [f"{r['label']} {r['peak_mem_mb']:.0f}" for r in meta["rows"] if r.get("peak_mem_mb")]
            if mem:
                parts.append(f"Peak memory of one forward, {meta['model']}, batch {meta['batch_size']} (MB above the "
                             f"process's memory before it; `{meta['command']}`): " + ", ".join(mem) + "\n")
    prof = Path(args.profile)
    if prof.is_file():
        data = json.loads(prof.read_text())
        parts.append("## Where the time goes\n\n`python benchmarks/profile_merging.py --model dinov2_vitb14` "
                     "(torch.profiler, one forward, batch 8, 322x322, r = 0.5; self CPU time per op):\n")
        for method, rep in data.items():
            top = ", ".join(f"{k} {ms:.0f} ms" for k, ms, _ in rep["top"][:6])
            parts.append(f"- **{method}**: {rep['total_ms']:.0f} ms in all; {top}")
        parts.append("")
    gpu = Path(args.gpu)
    if gpu.is_dir() and list(gpu.glob("*/table3.md")):
        parts.append("## On a GPU\n")
        for md in sorted(gpu.glob("*/table3.md")):
            parts.append(f"`benchmarks/gpu_table3.sh` ({md.parent.name}):\n\n" + md.read_text())
    write_page(parts, args.notes, args.out)


if __name__ == "__main__":
    main()
