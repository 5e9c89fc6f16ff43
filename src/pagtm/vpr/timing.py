"""Recall against measured time: every row of a table timed on this machine, at batch 1 (one
camera frame) and at the table's batch, paired against the unreduced model at the full input
(warm, interleaved, :func:`pagtm.vpr.tune.measure_latency`). FLOPs are not time: at batch 1 a
merge step's fixed cost is not shared, and a smaller input removes FLOPs without one."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from torch import nn

from .evaluate import RESIZE, Result
from .tune import Candidate, measure_latency

PRECISIONS = ("fp32", "bf16")  # what a row can be timed in: float32, or bf16 under autocast


def candidate(res: Result, size: int, precision: str = "fp32") -> Candidate:
    """The configuration of a table row: the unreduced model (at its own input for the equal-FLOPs
    rows) or a method at its r and options."""
    if res.method in ("none", RESIZE):
        return Candidate("none", 0.0, res.image_size or size, precision)
    opts = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in res.options.items()))
    return Candidate(res.method, res.r, size, precision, opts)


def time_results(model: nn.Module, results: Sequence[Result], size: int, batch_sizes: Sequence[int] = (1, 8),
                 repeats: int = 5, precision: str = "fp32", kernels=None,
                 progress: Callable[[Candidate], None] | None = None) -> None:
    """Set ``res.timing[batch] = {"ms": ms per image, "speedup": paired against the unreduced
    model at ``size``}`` on every result, for each batch size."""
    if precision not in PRECISIONS:
        raise ValueError(f"rows are timed in {' or '.join(PRECISIONS)} (autocast), not {precision}")
    reference = Candidate("none", 0.0, size, precision)
    cands = list(dict.fromkeys(candidate(res, size, precision) for res in results))
    timed = [c for c in cands if c != reference] or [reference]
    for batch in batch_sizes:
        lat = measure_latency(model, timed, reference, batch, repeats, kernels=kernels, progress=progress)
        ref_ms = sorted(v[2] for v in lat.values())[len(lat) // 2]  # the reference's median over the turns
        table = {c: {"ms": ms, "speedup": sp} for c, (ms, sp, _) in lat.items()}
        table.setdefault(reference, {"ms": ref_ms, "speedup": 1.0})
        for res in results:
            res.timing[batch] = dict(table[candidate(res, size, precision)])
