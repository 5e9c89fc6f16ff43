"""The search strategy: the goal, pruning along r chains, the choice, the fine stage, and
:func:`tune`, which measures and searches a space.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from torch import nn

from ...errors import InputError
from ...merging.hosts import find_host
from .latency import _read_latency, _write_latency, flops, measure_latency
from .results import Point, TuneResult
from .space import Candidate, Space, _feasible, candidates


def check_goal(budget_ms: float | None, max_drop: float | None) -> None:
    """Exactly one goal, a finite number in its range: ``budget_ms`` > 0, ``max_drop`` >= 0."""
    if (budget_ms is None) == (max_drop is None):
        raise InputError("give one of --budget-ms and --max-drop")
    if budget_ms is not None and not (math.isfinite(budget_ms) and budget_ms > 0):
        raise InputError(f"--budget-ms must be a finite number of milliseconds > 0, got {budget_ms:g}")
    if max_drop is not None and not (math.isfinite(max_drop) and max_drop >= 0):
        raise InputError(f"--max-drop must be a finite number of points >= 0, got {max_drop:g}")


def to_evaluate_for_budget(points: Sequence[Point], budget_ms: float) -> list[Point]:
    """Within the budget: the smallest r of every chain (a larger r of the same method, size and
    precision is taken to be no better) and, per precision, the unreduced model's largest input
    (a smaller one taken to be no better); slowest first."""
    best: dict[tuple, Point] = {}
    for p in points:
        if p.ms > budget_ms:
            continue
        c = p.candidate
        chain, rank = (("none", c.precision, c.runtime), c.size) if c.method == "none" else (c.chain, -c.r)
        if chain not in best or rank > best[chain][0]:
            best[chain] = (rank, p)
    return sorted((p for _, p in best.values()), key=lambda p: -p.ms)


def choose(points: Sequence[Point], reference: Point, budget_ms: float | None = None,
           max_drop: float | None = None) -> tuple[Point | None, str]:
    """The configuration asked for (a budget or a maximum drop) among the evaluated points, and why (one sentence).
    Ties in quality go to the faster one; None (with the reason) where nothing meets it."""
    done = [reference] + [p for p in points if p.quality is not None and p is not reference]
    if budget_ms is not None:
        fits = [p for p in done if p.ms <= budget_ms]
        if not fits:
            return None, f"no evaluated configuration runs within {budget_ms:g} ms per image here"
        pick = max(fits, key=lambda p: (p.quality, -p.ms))
        return pick, (f"the highest quality ({pick.quality:.1f}) of the {len(fits)} evaluated configurations within "
                      f"{budget_ms:g} ms per image ({pick.ms:.1f} ms, x{pick.speedup:.2f} the unreduced model)")
    if max_drop is None:
        raise ValueError("choose needs budget_ms or max_drop")
    ok = [p for p in done if reference.quality - p.quality <= max_drop]
    pick = min(ok, key=lambda p: (p.ms, -p.quality))  # the reference itself always qualifies
    return pick, (f"the fastest ({pick.ms:.1f} ms per image, x{pick.speedup:.2f}) of the {len(ok)} evaluated "
                  f"configurations within {max_drop:g} points of the unreduced model ({reference.quality:.1f}; "
                  f"this one {pick.quality:.1f})")


def search(points: Sequence[Point], reference: Point, evaluate: Callable[[Point], None],
           budget_ms: float | None = None, max_drop: float | None = None, exhaustive: bool = False,
           refine: Callable[[Point], Sequence[Point]] | None = None) -> tuple[Point | None, str, list[Point]]:
    """Evaluate quality where it can change the answer (module docstring), then refine around the
    choice. ``evaluate(point)`` fills ``point.quality``; ``refine(choice)`` returns new latency-
    measured points near it (the fine stage). Returns (choice, why, every point)."""
    if (budget_ms is None) == (max_drop is None):
        raise ValueError("give exactly one of budget_ms and max_drop")
    points = list(points)
    if reference.quality is None:
        evaluate(reference)
    if exhaustive:
        for p in points:
            if p.quality is None:
                evaluate(p)
    elif budget_ms is not None:
        for p in to_evaluate_for_budget(points, budget_ms):
            if p.quality is None:
                evaluate(p)
    else:
        for p in sorted(points, key=lambda p: p.ms):
            if p.quality is None:
                evaluate(p)
            if reference.quality - p.quality <= max_drop:
                break
    pick, why = choose(points, reference, budget_ms, max_drop)
    if pick is not None and refine is not None and pick.candidate.method != "none":
        extra = refine(pick)  # all of them reported; quality only where it can be chosen
        for p in extra:
            if budget_ms is None or p.ms <= budget_ms:
                evaluate(p)
        points += extra
        pick, why = choose(points, reference, budget_ms, max_drop)
    return pick, why, points


def tune(model: nn.Module, quality: Callable[[Candidate], tuple[float, tuple[float, float] | None, float | None]],
         size: int, batch: int, budget_ms: float | None = None, max_drop: float | None = None,
         space: Space | None = None, repeats: int = 5, exhaustive: bool = False, kernels=None,
         latency_cache: Path | None = None, machine: str = "", progress=None,
         quality_kind: str = "Recall@1") -> TuneResult:
    """Search ``space`` for ``budget_ms`` or ``max_drop`` (module docstring). ``quality(candidate)`` returns
    (quality %, its 95% interval, descriptor drift or None); the unreduced model at ``size`` is
    the reference. ``latency_cache``: a JSON file of measured latencies for ``machine`` (resume)."""
    space = space or Space()
    host = find_host(model)
    patch = host.patch_size()
    depth = len(host.blocks())
    check_goal(budget_ms, max_drop)
    reference = Candidate("none", 0.0, size, "fp32")
    cands = [c for c in candidates(space, size, patch) if c != reference and _feasible(c, patch, depth)]
    cached = _read_latency(latency_cache, machine, batch)

    def measure(cs: Sequence[Candidate]) -> list[Point]:
        for c in [reference] + list(cs):
            if c.label in cached:
                if progress is not None and c != reference:
                    progress(c)
                continue
            (ms, sp, ref_ms), = measure_latency(model, [c], reference, batch, repeats, kernels=kernels).values()
            cached[c.label] = {"ms": ms, "speedup": sp, "reference_ms": ref_ms, "gflops": flops(model, c)}
            _write_latency(latency_cache, machine, batch, cached)  # after each: an interrupted search resumes here
            if progress is not None and c != reference:
                progress(c)
        # latency = the reference's median over the whole search / the paired speed-up: on a shared
        # machine the load drifts within seconds, and a paired ratio is what survives it
        ref_ms = statistics.median(v["reference_ms"] for v in cached.values())
        return [Point(c, ref_ms / (1.0 if c == reference else cached[c.label]["speedup"]),
                      1.0 if c == reference else cached[c.label]["speedup"], cached[c.label]["gflops"]) for c in cs]

    ref_point = measure([reference])[0]
    ref_point.speedup = 1.0  # by definition; its ms is the median of every pairing's reference
    points = measure(cands)
    evaluated = 0

    measured: dict[Candidate, tuple] = {}

    def evaluate(p: Point) -> None:  # a compiled or exported configuration has its eager twin's quality
        nonlocal evaluated
        twin = replace(p.candidate, runtime="eager")
        if twin not in measured:
            measured[twin] = quality(twin)
            evaluated += 1
        p.quality, p.ci95, p.drift, *rest = measured[twin]
        p.hits = rest[0] if rest else None

    def refine(pick: Point) -> list[Point]:
        c = pick.candidate
        near = [round(c.r + d, 6) for d in (-space.fine_step, space.fine_step)]
        new = [replace(c, r=r) for r in near if 0 < r < 1 and replace(c, r=r) not in {p.candidate for p in points}]
        return measure([n for n in new if _feasible(n, patch, depth)])

    pick, why, points = search(points, ref_point, evaluate, budget_ms, max_drop, exhaustive, refine)
    result = TuneResult(points, ref_point, pick, why, evaluated, quality_kind)
    result.test_front()
    return result
