"""What :func:`pagtm.vpr.tune.tune` searches: candidates (method x r x input size x precision x
schedule x runtime) and the runtimes and precisions it takes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


from ... import merging
from ...errors import InputError
# How a configuration runs: eager torch, torch.compile (dynamic=False, inductor freezing: weights
# pre-packed, inference only), or exported to ONNX and run by ONNX Runtime or OpenVINO. A compiled
# graph merges exactly the tokens eager merges (tested), and an exported one is checked against
# eager before it is timed (bench.runtimes.EXPORT_TOLERANCE), so the quality of every runtime is
# the eager configuration's; only its latency is measured apart.
RUNTIMES = ("eager", "compile", "onnxruntime", "openvino")
EXPORTED = ("onnxruntime", "openvino")
# Exported graphs are searched in float32 only: their quality is the eager twin's, and only a
# float32 export can be checked to compute what eager computes.
EXPORTED_PRECISIONS = ("fp32",)
RESIZE_MIN_FRACTION = 0.6  # the unreduced model is tried down to this fraction of the input side


@dataclass(frozen=True)
class Candidate:
    """One configuration: ``method`` "none" is the unreduced model (at ``size``)."""

    method: str
    r: float
    size: int
    precision: str = "fp32"
    options: tuple[tuple[str, object], ...] = ()
    runtime: str = "eager"  # or "compile" (torch.compile, inductor freezing), "onnxruntime", "openvino" (RUNTIMES)

    @property
    def label(self) -> str:
        head = "unreduced" if self.method == "none" else f"{self.method} r={self.r:g}"
        opts = "".join(f" {k}={v}" for k, v in self.options)
        return (f"{head}{opts} @{self.size}px" + ("" if self.precision == "fp32" else f" {self.precision}")
                + ("" if self.runtime == "eager" else f" {self.runtime}"))

    @property
    def chain(self) -> tuple:
        """Configurations that differ only in r."""
        return (self.method, self.size, self.precision, self.options, self.runtime)


@dataclass
class Space:
    """What :func:`tune` searches. Empty ``methods``: every registered method (read at call time)."""

    methods: Sequence[str] = ()
    rs: Sequence[float] = (0.3, 0.5, 0.7)
    size_steps: int = 2  # the reduced methods also at the input side minus 2k patches, k = 1..size_steps
    precisions: Sequence[str] = ("fp32",)
    fine_step: float = 0.1
    runtimes: Sequence[str] = ("eager",)  # RUNTIMES; "compile" costs about a minute per configuration to build,
    # an exported runtime an ONNX export (1-2 min for ViT-S/14 on a 2-core CPU) and one check against eager
    # each method under each schedule: per block (the paper's) and stages (3 merge steps, the same FLOPs)
    schedules: Sequence[str] = ("blocks", "stages")


def candidates(space: Space, size: int, patch: int) -> list[Candidate]:
    """Every configuration of ``space`` at input side ``size``: the unreduced model at each patch
    multiple from RESIZE_MIN_FRACTION of it up to it, each method at each r at ``size`` and
    ``size_steps`` smaller sides, in every runtime (exported ones in EXPORTED_PRECISIONS only).
    A runtime that is unknown or not installed is an InputError before anything runs."""
    methods = list(space.methods) or list(merging.METHODS)
    out: list[Candidate] = []
    smallest = max(patch, math.ceil(RESIZE_MIN_FRACTION * size / patch) * patch)
    bad = [r for r in space.runtimes if r not in RUNTIMES]
    if bad:
        raise InputError(f"--runtimes {', '.join(bad)}: choose from {', '.join(RUNTIMES)}")
    from ...bench.runtimes import runtime_unavailable

    for runtime in space.runtimes:
        why = runtime_unavailable(runtime) if runtime in EXPORTED else None
        if why is not None:
            raise InputError(f"--runtimes {runtime}: {why}")
        for precision in space.precisions:
            if runtime in EXPORTED and precision not in EXPORTED_PRECISIONS:
                continue
            for side in range(size, smallest - 1, -patch):
                out.append(Candidate("none", 0.0, side, precision, runtime=runtime))
            for k in range(space.size_steps + 1):
                side = size - 2 * k * patch
                if side < patch:
                    break
                out.extend(Candidate(m, float(r), side, precision, schedule_options(sched), runtime)
                           for sched in space.schedules for m in methods if m != "none" for r in space.rs)
    return out


def schedule_options(schedule: str) -> tuple[tuple[str, object], ...]:
    """A candidate's options for a schedule: none for the paper's per-block one."""
    from ...merging.schedule import SCHEDULES

    if schedule not in SCHEDULES:
        raise InputError(f"--schedule {schedule}: choose from {', '.join(SCHEDULES)}")
    return () if schedule == "blocks" else (("schedule", schedule),)


def _feasible(c: Candidate, patch: int, depth: int) -> bool:
    if c.method == "none":
        return True
    cfg = merging.MergeConfig.from_options(c.method, c.r, **dict(c.options))
    try:
        merging.check_feasible(cfg, (c.size // patch) ** 2, depth)
    except ValueError:
        return False
    return True


# -- from names to written files: what `pagtm tune` runs ----------------------------------------

TUNE_PRECISIONS = ("fp32", "bf16")  # what the CPU search runs (autocast bf16 where the CPU has it)


def default_precisions(env: dict) -> list[str]:
    """The precisions this CPU runs natively (``pagtm.bench.report.environment``) that tune searches."""
    return [p for p in env.get("native_precisions") or ["fp32"] if p in TUNE_PRECISIONS]
