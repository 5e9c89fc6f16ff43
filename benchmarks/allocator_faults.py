"""Page faults and kernel time per forward with glibc's default allocator and with freed memory
kept (``pagtm.bench.allocator.keep_freed_memory``), each in a fresh process.

A random-weight ViT-S/14 at batch 24 has MLP activations (38 MB) above glibc's largest mmap
threshold, so by default they are mapped and faulted in afresh every forward; with freed memory
kept the heap is reused. The counts depend on the kernel, glibc and huge-page settings, which is
why this is a benchmark and not a test.

    python benchmarks/allocator_faults.py --out runs/allocator_faults
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
from pathlib import Path

from pagtm.bench.report import environment

_SCRIPT = textwrap.dedent("""
    import json, sys, torch, pagtm
    from pagtm.bench.allocator import KernelTime, keep_freed_memory
    kept = keep_freed_memory() if sys.argv[1] == "keep" else None
    model = pagtm.models.create_model("dinov2_vits14", depth=int(sys.argv[2])).eval()
    x = torch.randn(int(sys.argv[3]), 3, 224, 224)
    with torch.inference_mode():
        for _ in range(2):
            model(x)
        with KernelTime() as k:
            for _ in range(int(sys.argv[4])):
                model(x)
    print(json.dumps({"kept": kept, "faults": k.minor_faults, "system_s": k.system_s}))
""")


def run(mode: str, depth: int, batch: int, forwards: int) -> dict:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode, str(depth), str(batch), str(forwards)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--depth", type=int, default=5, help="blocks of the random-weight ViT-S/14")
    ap.add_argument("--batch-size", type=int, default=24)
    ap.add_argument("--forwards", type=int, default=3, help="timed forwards after two warm-ups")
    ap.add_argument("--out", default="runs/allocator_faults")
    args = ap.parse_args()
    env = environment()
    rows = {mode: run(mode, args.depth, args.batch_size, args.forwards) for mode in ("default", "keep")}
    print(f"# page faults per forward ({env['cpu']}, ViT-S/14 x{args.depth} blocks, batch {args.batch_size})")
    print("| allocator | minor faults / forward | kernel s / forward |")
    print("|---|---|---|")
    for mode, r in rows.items():
        label = "glibc default" if mode == "default" else "freed memory kept"
        print(f"| {label} | {r['faults'] / args.forwards:.0f} | {r['system_s'] / args.forwards:.3f} |")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "allocator_faults.json").write_text(json.dumps({"env": env, "args": vars(args), "rows": rows}, indent=2))
    print(f"wrote {out / 'allocator_faults.json'}")


if __name__ == "__main__":
    main()
