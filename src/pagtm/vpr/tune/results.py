"""What a search measured: each point (latency, quality, paired test) and the front.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, field

import numpy as np

from .space import Candidate


@dataclass
class Point:
    """A candidate with what was measured: ``ms`` per image at the batch size (the unreduced model's
    median over the whole search divided by ``speedup``, the paired ratio to it), ``quality`` Recall@1 (%) or label-free
    top-1 agreement (%), with its 95% interval; None where not evaluated (pruned)."""

    candidate: Candidate
    ms: float
    speedup: float
    gflops: float
    quality: float | None = None
    ci95: tuple[float, float] | None = None
    drift: float | None = None
    hits: np.ndarray | None = field(default=None, repr=False, compare=False)  # per query, for the paired test
    p: float | None = None  # exact McNemar against the unreduced model (the front's points)
    p_holm: float | None = None  # the same, Holm-corrected over the front

    def row(self) -> dict:
        return {"label": self.candidate.label, **asdict(self.candidate), "options": dict(self.candidate.options),
                "ms_per_image": round(self.ms, 3), "speedup": round(self.speedup, 4), "gflops": round(self.gflops, 3),
                "quality": None if self.quality is None else round(self.quality, 2),
                "ci95": None if self.ci95 is None else [round(v, 2) for v in self.ci95],
                "drift": None if self.drift is None else round(self.drift, 6),
                **({} if self.p is None else {"p_vs_reference": self.p, "p_holm": self.p_holm,
                                              "significant": self.p_holm < 0.05})}


def pareto_front(points: Iterable[Point]) -> list[Point]:
    """The evaluated points no other beats on both latency and quality, fastest first."""
    done = sorted((p for p in points if p.quality is not None), key=lambda p: (p.ms, -p.quality))
    front: list[Point] = []
    for p in done:
        if not front or p.quality > front[-1].quality:
            front.append(p)
    return front


# -- the whole search ----------------------------------------------------------------------

@dataclass
class TuneResult:
    points: list[Point]
    reference: Point
    choice: Point | None
    why: str
    evaluated: int
    quality_kind: str  # "Recall@1 (gem)" or "top-1 agreement (label-free)"

    @property
    def front(self) -> list[Point]:
        return pareto_front(self.points + [self.reference])

    def test_front(self) -> None:
        """Each point of the front (the choice among them) against the unreduced model: exact McNemar
        on the per-query hits of its quality, Holm-corrected over the front (one family)."""
        from ..stats import holm, mcnemar_exact

        ref = self.reference.hits
        tested = [p for p in self.front if p is not self.reference and p.hits is not None and ref is not None]
        for p in tested:
            p.p = mcnemar_exact(ref, p.hits)
        for p, adjusted in zip(tested, holm([p.p for p in tested])):
            p.p_holm = adjusted

    def markdown(self) -> str:
        front = {id(p) for p in self.front}
        lines = [f"| configuration | ms/image | speed-up | GFLOPs | {self.quality_kind} | 95% CI | front | "
                 "vs unreduced: p (Holm) |", "|---|---|---|---|---|---|---|---|"]
        for p in sorted([self.reference] + self.points, key=lambda p: p.ms):
            q = "pruned" if p.quality is None else f"{p.quality:.1f}"
            ci = "" if p.ci95 is None else f"{p.ci95[0]:.1f}-{p.ci95[1]:.1f}"
            mark = "chosen" if p is self.choice else ("yes" if id(p) in front else "")
            test = "" if p.p is None else f"{p.p:.3g} ({p.p_holm:.3g}{', significant' if p.p_holm < 0.05 else ''})"
            lines.append(f"| {p.candidate.label} | {p.ms:.1f} | x{p.speedup:.2f} | {p.gflops:.1f} | {q} | {ci} | {mark} "
                         f"| {test} |")
        tested = [p for p in self.front if p.p is not None]
        if tested:
            lines += ["", f"Front against the unreduced model: exact McNemar on per-query hits, {len(tested)} tests, "
                          f"Holm-corrected; {sum(p.p_holm < 0.05 for p in tested)} significant at 0.05."]
        return "\n".join(lines)
