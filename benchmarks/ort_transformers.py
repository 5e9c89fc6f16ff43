"""ONNX Runtime with and without its transformer optimizer (``onnxruntime.transformers``,
model_type "vit") on pagtm's exported graphs: which ops it fuses, how far the outputs move, and
the time, all configurations interleaved. Tried for the deployment page; not adopted.

    python benchmarks/ort_transformers.py --methods none,tome --out runs/ort_transformers
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _timing
import pagtm
from pagtm.bench.report import environment, machine_label
from pagtm.bench.runtimes import export_onnx, onnxruntime_session


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="dinov2_vits14")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--r", type=float, default=0.5)
    ap.add_argument("--methods", default="none,tome")
    ap.add_argument("--repeats", type=int, default=6)
    _timing.add_memory_flag(ap)
    ap.add_argument("--out", default="runs/ort_transformers")
    args = ap.parse_args()
    malloc = _timing.prepare(args)
    from onnxruntime.transformers.optimizer import optimize_model

    images = np.random.default_rng(0).standard_normal((args.batch_size, 3, args.size, args.size)).astype(np.float32)
    runs, fused = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for method in args.methods.split(","):
            model = _timing.load_model(args.model).eval()
            if method != "none":
                pagtm.apply(model, method, r=args.r)
            plain = export_onnx(model, Path(tmp) / f"{method}.onnx", args.size, args.batch_size)
            heads, width = model.blocks[0].attn.num_heads, model.embed_dim
            opt = optimize_model(str(plain), model_type="vit", num_heads=heads, hidden_size=width, opt_level=0)
            optimized = Path(tmp) / f"{method}_optimized.onnx"
            opt.save_model_to_file(str(optimized))
            fused[method] = {k: v for k, v in opt.get_fused_operator_statistics().items() if v}
            runs[method] = onnxruntime_session(plain)
            runs[f"{method}, optimized"] = onnxruntime_session(optimized)
        outs = {k: f(images) for k, f in runs.items()}  # also the warm-up
        times: dict[str, list[float]] = {k: [] for k in runs}
        for _ in range(args.repeats):
            for k, f in runs.items():
                start = time.perf_counter()
                f(images)
                times[k].append(time.perf_counter() - start)
    rows = []
    for k, ts in times.items():
        method = k.split(",")[0]
        diff = float(np.abs(outs[k][1] - outs[method][1]).max())
        rows.append({"config": k, "median_ms": 1000 * statistics.median(ts), "min_ms": 1000 * min(ts),
                     "max_abs_diff": diff, "fused": fused[method] if "optimized" in k else {}})
    title = (f"{args.model}, {args.size}x{args.size}, batch {args.batch_size}, r = {args.r}, onnxruntime CPU, "
             f"{args.repeats} repeats, {machine_label(environment())}, malloc: {malloc}")
    lines = [title, "", "| Configuration | Latency ms (median) | min | Max abs diff to the plain export | Fused ops |",
             "|---|---|---|---|---|"]
    for r in rows:
        ops = ", ".join(f"{k} {v}" for k, v in r["fused"].items()) or "-"
        lines.append(f"| {r['config']} | {r['median_ms']:.0f} | {r['min_ms']:.0f} | {r['max_abs_diff']:.1e} | {ops} |")
    print("\n".join(lines))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ort_transformers.md").write_text("\n".join(lines) + "\n")
    (out / "ort_transformers.json").write_text(json.dumps(
        {"command": "python benchmarks/ort_transformers.py " + " ".join(sys.argv[1:]), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
