"""Recall against measured time: every row of a table timed on this machine, at batch 1 (one
camera frame) and at the table's batch, paired against the unreduced model at the full input
(warm, interleaved, :func:`pagtm.vpr.tune.measure_latency`). FLOPs are not time: at batch 1 a
merge step's fixed cost is not shared, and a smaller input removes FLOPs without one."""

from __future__ import annotations

import statistics
import subprocess
from collections.abc import Callable, Sequence

from torch import nn

from .evaluate import RESIZE, Result
from .tune import TUNE_PRECISIONS, Candidate, measure_latency

PRECISIONS = TUNE_PRECISIONS  # what a row can be timed in: float32, or bf16 under autocast


def candidate(res: Result, size: int, precision: str = "fp32") -> Candidate:
    """The configuration of a table row: the unreduced model (at its own input for the equal-FLOPs
    rows) or a method at its r and options."""
    if res.method in ("none", RESIZE):
        return Candidate("none", 0.0, res.image_size or size, precision)
    opts = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in res.options.items()))
    return Candidate(res.method, res.r, size, precision, opts)


def timed_configurations(results: Sequence[Result], size: int, precision: str = "fp32") -> list[Candidate]:
    """The configurations :func:`time_results` times at each batch size: every row's, once, the
    unreduced model at ``size`` (the reference) only where no other row is."""
    reference = Candidate("none", 0.0, size, precision)
    cands = list(dict.fromkeys(candidate(res, size, precision) for res in results))
    return [c for c in cands if c != reference] or [reference]


def time_results(model: nn.Module, results: Sequence[Result], size: int, batch_sizes: Sequence[int] = (1, 8),
                 repeats: int = 5, precision: str = "fp32", kernels=None,
                 progress: Callable[[Candidate], None] | None = None) -> dict:
    """Set ``res.timing[batch] = {"ms": ms per image, "speedup": paired against the unreduced
    model at ``size``}`` on every result, for each batch size. Returns how and where they were
    timed (for the report's metadata: batch sizes, repeats, the machine and its load)."""
    from ..bench.report import environment, machine_label

    if precision not in PRECISIONS:
        raise ValueError(f"rows are timed in {' or '.join(PRECISIONS)} (autocast), not {precision}")
    reference = Candidate("none", 0.0, size, precision)
    timed = timed_configurations(results, size, precision)
    for batch in batch_sizes:
        lat = measure_latency(model, timed, reference, batch, repeats, kernels=kernels, progress=progress)
        table = {c: {"ms": ms, "speedup": sp} for c, (ms, sp, _) in lat.items()}
        # the reference's own row: its median over every pairing's turns
        table.setdefault(reference, {"ms": statistics.median(v[2] for v in lat.values()), "speedup": 1.0})
        for res in results:
            res.timing[batch] = dict(table[candidate(res, size, precision)])
    env = environment()
    return {"batch_sizes": list(batch_sizes), "repeats": repeats, "machine": machine_label(env), "env": env,
            "uptime": _uptime(), "reference": f"unreduced at {size}px",
            "how": "paired against the reference, warm, interleaved"}


def _uptime() -> str:
    """The machine's load as ``uptime`` prints it ("" where there is no such command)."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""
