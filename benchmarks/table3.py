"""Table III of the paper on this machine: ViT-B/14 (random weights: cost does not depend on
them) and the embedded ViT-S/14 at 322x322, methods x r, all configurations interleaved.

    python benchmarks/table3.py --batch-size 8 --repeats 7 --out runs/table3
"""

from __future__ import annotations

import os

os.environ.setdefault("ONEDNN_PRIMITIVE_CACHE_CAPACITY", "8192")  # see pagtm.bench.throughput.keep_kernels_cached

import argparse
import json
from pathlib import Path

import torch

import pagtm
from pagtm.bench import Config, bench, markdown_table
from pagtm.bench.report import environment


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
    ap.add_argument("--out", default="runs/table3")
    args = ap.parse_args()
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
        images = torch.randn(args.batch_size, 3, args.size, args.size, device=args.device)
        rows = bench(model, configs, images, repeats=args.repeats, autocast_dtype=torch.float16 if args.fp16 else torch.bfloat16 if args.bf16 else None)
        precision = "fp16 autocast" if args.fp16 else "bf16 autocast" if args.bf16 else "fp32"
        title = (f"{name}, {args.size}x{args.size}, batch {args.batch_size}, {args.device}, {precision} "
                 f"({env['cuda'] or env['processor']}, {env['threads']} threads)")
        table = markdown_table(rows)
        print(f"\n{title}\n\n{table}")
        text.append(f"### {title}\n\n{table}")
        results["tables"][name] = rows
    (out / "table3.md").write_text("\n\n".join(text) + "\n")
    (out / "table3.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
