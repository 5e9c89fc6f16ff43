"""Table III of the paper on this machine: ViT-B/14 (random weights: cost does not depend on
them) and the embedded ViT-S/14 at 322x322, methods x r, all configurations interleaved.

    python benchmarks/table3.py --batch-size 8 --repeats 7 --out runs/table3
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

import _timing
import pagtm
from pagtm.bench import Config, bench, markdown_table
from pagtm.bench.report import environment, machine_label
from pagtm.kernels import build, resolve


def without_brgemm(device: str) -> dict:
    """The kernel request of the rows 'batched': PAGTM's attention without oneDNN's brgemm (float32
    ATen matmuls per (image, head), 16-bit batched around the fused softmax)."""
    from pagtm.kernels.policy import DTYPES, attention_unavailable

    return {"attention": {d: next(p for p in (("per-head",) if d == torch.float32 else ("fused",)) + ("torch",)
                                  if attention_unavailable(p, d, device) is None) for d in DTYPES}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--models", default="dinov2_vitb14,dinov2_vits14")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--rs", default="0.3,0.5,0.7")
    ap.add_argument("--methods", default=",".join(pagtm.merging.METHODS), help="registered methods, comma-separated")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--fp16", action="store_true", help="float16 autocast (GPU)")
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast (AMX CPUs, GPUs)")
    ap.add_argument("--cls-importance", action="store_true",
                    help="also time PAGTM with importance='cls' (CLS-row importance next to SDPA)")
    ap.add_argument("--unfused", action="store_true",
                    help="also time PAGTM without the C++ attention kernels (pagtm.kernels), in the same run")
    ap.add_argument("--unpadded", default="",
                    help="also time these methods (comma-separated) with SDPA on unpadded keys in bf16/fp16 "
                         "(pagtm.kernels.sdpa), in the same run")
    ap.add_argument("--batched", action="store_true",
                    help="also time PAGTM without the brgemm attention kernel (kernels: attention without brgemm, "
                         "bf16/fp16 batched, bmm, fused softmax, bmm; float32 ATen matmuls per (image, head)), "
                         "in the same run")
    ap.add_argument("--torch-select", action="store_true",
                    help="also time PAGTM with its pair selection in torch ops instead of the fused kernel "
                         "(kernels: select=torch), in the same run")
    ap.add_argument("--runs", type=int, default=1,
                    help="repeat the whole interleaved timing this many times and add a table of the paired "
                         "speed-ups of every run with their median (this CPU's speed changes between runs)")
    _timing.add_memory_flag(ap)
    ap.add_argument("--out", default="runs/table3")
    args = ap.parse_args()
    malloc = _timing.prepare(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = environment()
    import sys

    results = {"env": env, "args": vars(args), "command": "python benchmarks/table3.py " + " ".join(sys.argv[1:]),
               "tables": {}}
    text = []
    for name in args.models.split(","):
        model = pagtm.models.load(name) if name == "dinov2_vits14" else pagtm.models.create_model(name)
        model = model.to(args.device)
        configs = [Config("none", 0.0)]
        for r in args.rs.split(","):
            configs += [Config(m, float(r)) for m in args.methods.split(",")]
            if args.cls_importance:
                configs.append(Config("pagtm", float(r), {"importance": "cls"}))
            if args.unfused:
                configs.append(Config("pagtm", float(r), kernels={"attention": "torch"}, variant="unfused"))
            configs += [Config(m, float(r), kernels={"pad_keys": False}, variant="unpadded")
                        for m in args.unpadded.split(",") if m]
            if args.batched:
                configs.append(Config("pagtm", float(r), kernels=without_brgemm(args.device), variant="batched"))
            if args.torch_select:
                configs.append(Config("pagtm", float(r), kernels={"select": "torch"}, variant="torch-select"))
        images = torch.randn(args.batch_size, 3, args.size, args.size, device=args.device)
        amp = torch.float16 if args.fp16 else torch.bfloat16 if args.bf16 else None
        rows = bench(model, configs, images, repeats=args.repeats, autocast_dtype=amp)
        if args.runs > 1:
            more = [bench(model, configs, images, repeats=args.repeats, autocast_dtype=amp) for _ in range(args.runs - 1)]
            every = [rows] + more
            for i, row in enumerate(rows):
                row["speedup_paired_runs"] = [run[i].get("speedup_paired") for run in every]
                row["vs_tome_paired_runs"] = [run[i].get("vs_tome_paired") for run in every]
        precision = "fp16 autocast" if args.fp16 else "bf16 autocast" if args.bf16 else "fp32"
        title = (f"{name}, {args.size}x{args.size}, batch {args.batch_size}, {args.device}, {precision} "
                 f"({machine_label(env)}, {env['threads']} threads), malloc: {malloc}, "
                 f"{resolve('auto', args.device).describe(amp or torch.float32)}"
                 + (" (rows 'unfused': attention torch)" if args.unfused else "")
                 + (" (rows 'batched': attention without brgemm)" if args.batched else "")
                 + (" (rows 'torch-select': pair selection torch)" if args.torch_select else "")
                 + (" (rows 'unpadded': SDPA keys unpadded)" if args.unpadded else ""))
        table = markdown_table(rows)
        if args.runs > 1:
            table += "\n\n" + runs_table(rows, args.runs)
        print(f"\n{title}\n\n{table}")
        text.append(f"### {title}\n\n{table}")
        results["tables"][name] = rows
    results["kernel_build"] = build.status()
    (out / "table3.md").write_text("\n\n".join(text) + "\n")
    (out / "table3.json").write_text(json.dumps(results, indent=2))


def runs_table(rows: list[dict], runs: int) -> str:
    """Paired speed-up of every run (the table above is the first) and their median."""
    import statistics

    lines = [f"Paired speed-up in each of {runs} runs, and the median (gain / ideal and vs ToMe from the medians):", "",
             "| Method | r | " + " | ".join(f"run {i + 1}" for i in range(runs)) + " | median | Gain / ideal gain | vs ToMe |",
             "|---|---|" + "---|" * (runs + 3)]
    for row in rows:
        sp = row.get("speedup_paired_runs")
        if not sp or sp[0] is None:
            continue
        med = statistics.median(sp)
        ideal = row["ideal_gain_pct"] / 100
        vt = [v for v in row["vs_tome_paired_runs"] if v is not None]
        label = row["label"].split("@")[0] + (" " + ",".join(f"{k}={v}" for k, v in row["options"].items())
                                              if row["options"] else "") + (" " + row["variant"] if row.get("variant") else "")
        lines.append(f"| {label} | {row['r']:g} | " + " | ".join(f"x{v:.3f}" for v in sp) + f" | x{med:.3f} | "
                     + (f"{100 * (med - 1) / ideal:.0f}%" if ideal > 0 else "-") + " | "
                     + (f"{100 * statistics.median(vt):.0f}%" if vt else "-") + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
