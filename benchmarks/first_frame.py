"""The first patched frame on a fresh machine, against a warm frame.

    python benchmarks/first_frame.py --out runs/first_frame.json

Each case runs in a new Python process with its own, empty torch extension folder
(``TORCH_EXTENSIONS_DIR``) and pagtm cache (``PAGTM_CACHE``), so nothing of this machine's
earlier runs is reused:

- ``fresh``: a machine where pagtm's C++ kernels were never built. ``pagtm.apply`` ("auto") starts
  their build in the background and patches with the torch paths; the frames meanwhile, then the
  frames of a model patched again once the build is done.
- ``built``: the same folders a second time (the kernels compiled by ``fresh``): what every later
  process, and a machine set up with the README's install command (``pagtm kernel``), sees.
- ``wait``: the fresh machine with the build forced before the first frame (``pagtm kernel``'s
  cost, i.e. what a first frame would pay if it waited for the compiler).

Times are wall-clock seconds of each phase: import, the embedded weights' conversion and load, the
patch, the first forward (cold), then warm forwards (median). The first frame is the patch plus
the first forward.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import json, statistics, sys, time
t0 = time.perf_counter()
import torch
import pagtm
from pagtm.kernels import build
t_import = time.perf_counter() - t0
mode, method, r, size, warm_n = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
out = {"mode": mode, "import_s": t_import, "built_on_disk": build.built_on_disk()}
if mode == "wait":
    t = time.perf_counter(); build.load(); out["build_s"] = time.perf_counter() - t
t = time.perf_counter(); model = pagtm.models.load("dinov2_vits14"); out["load_s"] = time.perf_counter() - t
x = torch.randn(1, 3, size, size)

def frames(n):
    times = []
    for _ in range(n):
        s = time.perf_counter()
        model.forward_features(x)
        times.append(time.perf_counter() - s)
    return times

with torch.inference_mode():
    t = time.perf_counter(); pagtm.apply(model, method, r); out["apply_s"] = time.perf_counter() - t
    out["policy"] = pagtm.context(model).kernels.describe(torch.float32)
    t = time.perf_counter(); model.forward_features(x); out["first_forward_s"] = time.perf_counter() - t
    out["first_frame_s"] = out["apply_s"] + out["first_forward_s"]
    warm = frames(warm_n)
    out["warm_s"] = statistics.median(warm)
    out["building_after_warm"] = build.building()
    if build.building():
        t = time.perf_counter(); build.wait(); out["build_wait_s"] = time.perf_counter() - t
    pagtm.apply(model, method, r)
    out["policy_after"] = pagtm.context(model).kernels.describe(torch.float32)
    frames(2)
    out["warm_after_build_s"] = statistics.median(frames(warm_n))
out["build_status"] = build.status()
print("RESULT " + json.dumps(out))
"""


def run_case(mode: str, ext_dir: str, cache_dir: str, args) -> dict:
    env = {**os.environ, "TORCH_EXTENSIONS_DIR": ext_dir, "PAGTM_CACHE": cache_dir}
    env.pop("PAGTM_KERNELS", None)
    proc = subprocess.run([sys.executable, "-c", CHILD, mode, args.method, str(args.r), str(args.size),
                           str(args.warm)], env=env, capture_output=True, text=True, check=True)
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--method", default="pagtm")
    ap.add_argument("--r", type=float, default=0.5)
    ap.add_argument("--size", type=int, default=322)
    ap.add_argument("--warm", type=int, default=10, help="warm forwards timed after the first")
    ap.add_argument("--out", default="runs/first_frame.json")
    args = ap.parse_args()
    from pagtm.bench.report import environment, machine_label

    env = environment()
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    cases = []
    with tempfile.TemporaryDirectory() as ext, tempfile.TemporaryDirectory() as cache:
        cases.append(run_case("fresh", ext, cache, args))
        cases.append(run_case("built", ext, cache, args))
    with tempfile.TemporaryDirectory() as ext, tempfile.TemporaryDirectory() as cache:
        cases.append(run_case("wait", ext, cache, args))
    print(f"dinov2_vits14 {args.method} r={args.r:g}, {args.size}x{args.size}, batch 1, fp32 eager "
          f"({machine_label(env)}, {env['threads']} threads), torch {env['torch']}; {load}\n")
    print("| case | import s | weights s | build s | first frame s (patch + first forward) | warm frame s | "
          "first / warm | warm after the build s |\n|---|---|---|---|---|---|---|---|")
    for c in cases:
        build_s = c.get("build_s") or c["build_status"].get("build_s")
        print(f"| {c['mode']} | {c['import_s']:.1f} | {c['load_s']:.1f} | "
              f"{'-' if build_s is None else f'{build_s:.0f}'} | {c['first_frame_s']:.3f} | {c['warm_s']:.3f} | "
              f"x{c['first_frame_s'] / c['warm_s']:.2f} | {c['warm_after_build_s']:.3f} |")
    for c in cases:
        print(f"\n{c['mode']}: first patch {c['policy']}\n  after the build: {c['policy_after']}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"env": env, "uptime": load, "command": " ".join(sys.argv),
                                          "cases": cases}, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
