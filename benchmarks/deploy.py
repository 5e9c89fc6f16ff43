"""Fast where it is deployed: one interleaved run of every precision and runtime on this CPU.

    python benchmarks/deploy.py --model dinov2_vits14 --batch-size 8 --repeats 8 --out runs/deploy

Rows: eager fp32 (the reference), bf16 autocast, bf16 weights (model.to(bfloat16)),
torch.compile (--compile: of bf16 autocast and bf16 weights; ``compile-fp32`` in --runtimes: of
float32, for CPUs without native bf16), ONNX Runtime fp32 and OpenVINO fp32/bf16, each unreduced and with
every method at --r. Speed-ups are paired per repeat against eager fp32 unreduced and against
the same runtime unreduced. First-call latency (cold) is reported next to the warm median;
"Build s" is the compile (torch.compile) before that first call.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import statistics
import tempfile
import warnings
from pathlib import Path

import torch

import _timing
import pagtm
from pagtm.kernels.cpu import emulation_warning
from pagtm.bench.report import environment, machine_label
from pagtm.bench.runtimes import export_onnx, exported_runner, torch_runner
from pagtm.bench.throughput import time_callables


TORCH_RUNTIMES = ("eager", "bf16", "bf16-weights", "compile-fp32", "compile-bf16", "compile-bf16-weights")
EXPORTED_RUNTIMES = ("onnxruntime", "openvino", "openvino-bf16")
DEFAULT_RUNTIMES = "eager,bf16,bf16-weights,onnxruntime,openvino,openvino-bf16"


def default_runtimes(bf16_emulated: bool) -> tuple[list[str], list[str]]:
    """The default runtimes, and those left out: on a CPU without AMX/AVX512-BF16 every bf16
    runtime is several times slower than float32 (OpenVINO's about 46x: one forward of ViT-S/14
    at batch 8 took 131 s), so a default run would spend most of its hour there."""
    names = DEFAULT_RUNTIMES.split(",")
    if not bf16_emulated:
        return names, []
    return [n for n in names if "bf16" not in n], [n for n in names if "bf16" in n]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="dinov2_vits14")
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--r", type=float, default=0.5)
    ap.add_argument("--methods", default=",".join(pagtm.merging.METHODS))
    ap.add_argument("--runtimes", default=None,
                    help=f"comma-separated, from {', '.join(TORCH_RUNTIMES + EXPORTED_RUNTIMES)} (default: "
                    f"{DEFAULT_RUNTIMES}; on a CPU that emulates bf16, its bf16 runtimes are left out unless named)")
    ap.add_argument("--compile", action="store_true", help="also torch.compile (bf16 autocast, and bf16 weights "
                    "with inductor freezing); slow to build")
    _timing.add_memory_flag(ap)
    ap.add_argument("--out", default="runs/deploy")
    args = ap.parse_args()
    malloc = _timing.prepare(args)
    base = _timing.load_model(args.model)
    x = torch.randn(args.batch_size, 3, args.size, args.size, generator=torch.Generator().manual_seed(0))
    methods = ["none"] + [m for m in args.methods.split(",") if m]
    warning = emulation_warning("cpu", torch.bfloat16)
    if args.runtimes is None:
        runtimes, left_out = default_runtimes(warning is not None)
        if left_out:
            print(f"note: {', '.join(left_out)} left out of the default runtimes: {warning}. Name them in "
                  "--runtimes to time them anyway.", file=sys.stderr)
    else:
        runtimes = [r for r in args.runtimes.split(",") if r]
    runtimes += ["compile-bf16", "compile-bf16-weights"] if args.compile else []
    unknown = [r for r in runtimes if r not in TORCH_RUNTIMES + EXPORTED_RUNTIMES]
    if unknown:
        raise SystemExit(f"--runtimes: unknown {', '.join(unknown)}; choose from {', '.join(TORCH_RUNTIMES + EXPORTED_RUNTIMES)}")
    if any("bf16" in r for r in runtimes) and warning:
        print(f"warning: {warning}", file=sys.stderr)
    tmp = Path(tempfile.mkdtemp(prefix="pagtm-deploy-"))
    runners = {}
    for rt in runtimes:
        for m in methods:
            model = copy.deepcopy(base)
            if m != "none":
                pagtm.apply(model, m, r=args.r)
            label = f"{rt}/{m}"
            if rt in TORCH_RUNTIMES:
                inp = x
                if rt in ("bf16-weights", "compile-bf16-weights"):
                    model, inp = model.to(torch.bfloat16), x.to(torch.bfloat16)
                amp = torch.bfloat16 if rt in ("bf16", "compile-bf16") else None
                runners[label] = torch_runner(model, inp, amp, compiled=rt.startswith("compile"),
                                              freezing=rt in ("compile-bf16-weights", "compile-fp32"))
            else:
                path = tmp / f"{m}.onnx"  # one export per method, shared by the exported runtimes
                if not path.exists():
                    export_onnx(model, path, args.size, args.batch_size)
                name = "onnxruntime" if rt == "onnxruntime" else "openvino"
                runners[label] = exported_runner(path, name, x, "bf16" if rt == "openvino-bf16" else "fp32")
            print(f"prepared {label}", flush=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        timings, cold = time_callables(runners, args.batch_size, repeats=args.repeats)
    ref = timings["eager/none"].seconds
    rows = []
    for label, t in timings.items():
        rt, m = label.split("/")
        same = timings[f"{rt}/none"].seconds
        rows.append({
            "runtime": rt, "method": m, "r": 0.0 if m == "none" else args.r,
            "latency_ms": 1000 * t.median, "cold_ms": 1000 * cold[label], "images_per_s": t.images_per_s,
            "build_s": getattr(runners[label], "build_s", 0.0),
            "vs_eager_fp32_none": statistics.median(a / b for a, b in zip(ref, t.seconds)),
            "vs_same_runtime_none": statistics.median(a / b for a, b in zip(same, t.seconds)),
            "latencies_ms": [1000 * s for s in t.seconds],
            "page_faults": statistics.median(t.page_faults),
        })
    env = environment()
    head = (f"{args.model}, {args.size}x{args.size}, batch {args.batch_size}, r = {args.r:g}, {args.repeats} repeats, "
            f"torch {env['torch']}, {machine_label(env)}, {env['threads']} threads, malloc: {malloc}")
    lines = [head, "", "| Runtime | Method | Latency ms (median) | First call ms | Imgs/s | vs eager fp32 unreduced "
             "| vs same runtime unreduced | Build s | Page faults / forward |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['runtime']} | {r['method']} | {r['latency_ms']:.0f} | {r['cold_ms']:.0f} | "
                     f"{r['images_per_s']:.2f} | x{r['vs_eager_fp32_none']:.2f} | x{r['vs_same_runtime_none']:.3f} | "
                     f"{r['build_s']:.0f} | {r['page_faults'] / 1000:.1f}k |")
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "deploy.md").write_text(text + "\n")
    flags = " ".join(f"--{k.replace('_', '-')}" + ("" if v is True else f" {v}")
                     for k, v in vars(args).items() if v not in (False, None))
    (out / "deploy.json").write_text(json.dumps({"command": f"python benchmarks/deploy.py {flags}", "env": env,
                                                 "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
