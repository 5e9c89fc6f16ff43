"""Shared by the timed benchmarks: the allocator flag, what runs before the first forward, the model."""

from __future__ import annotations

import argparse

from torch import nn

from pagtm.bench.allocator import choose_allocator
from pagtm.bench.throughput import keep_kernels_cached

KEEP_FREED_MEMORY_HELP = "glibc malloc keeps freed memory (no page faults per forward; pagtm.bench.allocator)"


def add_memory_flag(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--keep-freed-memory", action="store_true", help=KEEP_FREED_MEMORY_HELP)


def prepare(args: argparse.Namespace) -> str:
    """Before the first oneDNN op: keep kernels cached (configurations interleave) and pick the
    allocator. Returns its label for the table titles; exits naming the flag where it is refused."""
    keep_kernels_cached()
    from pagtm.kernels import build

    build.ops_or_none()  # built (or found) now: no configuration is timed while the compiler runs
    try:
        return choose_allocator(args.keep_freed_memory)
    except RuntimeError as e:
        raise SystemExit(f"--keep-freed-memory: {e}") from None


def load_model(name: str) -> nn.Module:
    """The embedded ViT-S/14 with its weights; any other model with random weights (its cost
    does not depend on them)."""
    from pagtm.bench.run import load_model as load

    return load(name)


def share_of_ideal(speedup: float, ideal: float) -> float | None:
    """The part of the FLOP-ideal gain that became time: (speed-up - 1) / (ideal - 1); None
    where there is no gain to share (the unreduced row)."""
    return (speedup - 1) / (ideal - 1) if ideal > 1 else None


def write_json(path: str, out: dict) -> None:
    """The machine-labelled JSON of a benchmark, its folder made, and a line saying where."""
    import json
    from pathlib import Path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(out, indent=2))
    print(f"\nwrote {path}")


def uptime() -> str:
    """``uptime``'s line (the load beside a timed run), for the JSON."""
    import subprocess

    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
