"""Evidence for a comparison: intervals, paired tests, their correction, and ground-truth-free fidelity.

With 200 queries one query moves Recall@1 by 0.5 points, so a table needs to say which
differences are real: a percentile bootstrap over queries for each Recall@N, an exact McNemar
test on the per-query hits of two configurations evaluated on the same queries, and two
measures of how far a reduced model is from the unreduced one that need no ground truth (the
share of queries whose top-1 match is the unreduced model's, tested like hits; each image's
descriptor drift, tested with Wilcoxon's signed-rank test). A table makes many such tests, so
the p-values of each family (one measure, one table) are Holm-Bonferroni adjusted
(:func:`holm`), and a difference is called significant only after that.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

ALPHA = 0.05


def hits_at_n(predictions: np.ndarray, positives: Sequence[np.ndarray], values: Sequence[int]) -> dict[int, np.ndarray]:
    """Per-query hits: {N: bool [Q]} True where a positive is among the top-N predictions."""
    first = np.full(len(predictions), np.inf)
    for q, pred in enumerate(predictions):
        found = np.flatnonzero(np.isin(pred, positives[q]))
        if found.size:
            first[q] = found[0]
    return {n: first < n for n in values}


def bootstrap_ci(hits: np.ndarray, n_boot: int = 10_000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval (in %) of the hit rate, resampling queries with replacement."""
    hits = np.asarray(hits, dtype=np.float64)
    if hits.size == 0:
        raise ValueError("no queries to bootstrap")
    rng = np.random.default_rng(seed)
    means = hits[rng.integers(0, hits.size, size=(n_boot, hits.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return 100.0 * float(lo), 100.0 * float(hi)


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided exact McNemar p-value for paired hits a, b: bool [Q] on the same queries.

    Only discordant queries count: n01 (a misses, b hits) and n10; under the null each is
    Binomial(n01 + n10, 1/2). p = min(1, 2 P(X <= min(n01, n10)))."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"paired hits need the same queries: {a.shape} vs {b.shape}")
    n10, n01 = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = n10 + n01
    if n == 0:
        return 1.0
    k = min(n10, n01)
    # exact integers, one correctly rounded division: 2.0**n overflows a float from n = 1024 on
    # (thousands of discordant queries, e.g. Nordland's both directions), and the quotient
    # underflows to 0.0 only below the smallest float
    tail = sum(math.comb(n, i) for i in range(k + 1)) / (1 << n)
    return min(1.0, 2.0 * tail)


def image_drift(reference: np.ndarray, reduced: np.ndarray) -> np.ndarray:
    """1 - cosine between each image's reduced and unreduced descriptor: [N] (0: unchanged)."""
    reference, reduced = np.asarray(reference, np.float64), np.asarray(reduced, np.float64)
    r = reference / np.maximum(np.linalg.norm(reference, axis=1, keepdims=True), 1e-12)
    d = reduced / np.maximum(np.linalg.norm(reduced, axis=1, keepdims=True), 1e-12)
    return np.clip(1.0 - np.sum(r * d, axis=1), 0.0, 2.0)  # clip: rounding below 0


def descriptor_drift(reference: np.ndarray, reduced: np.ndarray) -> float:
    """Mean 1 - cosine between each image's reduced and unreduced descriptor (0: unchanged)."""
    return float(np.mean(image_drift(reference, reduced)))


def agreement_hits(reference_top1: np.ndarray, reduced_top1: np.ndarray) -> np.ndarray:
    """Per query: whether its top-1 database match is the unreduced model's, bool [Q]."""
    return np.asarray(reference_top1) == np.asarray(reduced_top1)


def top1_agreement(reference_top1: np.ndarray, reduced_top1: np.ndarray) -> float:
    """Share of queries whose top-1 database match is the unreduced model's (1: identical)."""
    return float(np.mean(agreement_hits(reference_top1, reduced_top1)))


def bootstrap_mean_ci(values: np.ndarray, n_boot: int = 10_000, level: float = 0.95, seed: int = 0
                      ) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` [N], resampling them with replacement
    (in chunks, so that thousands of images need little memory)."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        raise ValueError("no values to bootstrap")
    rng = np.random.default_rng(seed)
    chunk = max(1, 2_000_000 // values.size)
    means = np.concatenate([values[rng.integers(0, values.size, size=(min(chunk, n_boot - i), values.size))]
                            .mean(axis=1) for i in range(0, n_boot, chunk)])
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def wilcoxon_signed_rank(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided p-value of Wilcoxon's signed-rank test on paired values a, b: [N] (the same images).

    Pairs with equal values are dropped (Wilcoxon's own rule); tied absolute differences share
    their mean rank; the statistic is referred to its normal approximation with the tie correction
    and a continuity correction of 1/2 (the images here number hundreds to thousands)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired values need the same images: {a.shape} vs {b.shape}")
    d = (a - b)[a != b]
    n = d.size
    if n == 0:
        return 1.0
    absd = np.abs(d)
    order = np.argsort(absd, kind="stable")
    ranks = np.empty(n)
    ranks[order] = np.arange(1, n + 1)
    _, inverse, counts = np.unique(absd, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    ranks = (sums / counts)[inverse]  # mean rank within each group of ties
    w_plus = float(ranks[d > 0].sum())
    mean = n * (n + 1) / 4.0
    var = n * (n + 1) * (2 * n + 1) / 24.0 - float(np.sum(counts**3 - counts)) / 48.0
    if var <= 0:
        return 1.0
    z = (abs(w_plus - mean) - 0.5) / math.sqrt(var)
    return min(1.0, math.erfc(max(z, 0.0) / math.sqrt(2.0)))


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values of one family of m tests, in the given order: the i-th
    smallest p is multiplied by m - i + 1, made non-decreasing along that order, capped at 1. A
    test is significant at level alpha after the correction when its adjusted p < alpha (this
    controls the chance of any false finding in the family at alpha)."""
    p = np.asarray(list(pvalues), dtype=np.float64)
    m = p.size
    if m == 0:
        return []
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(scaled)
    return [float(x) for x in adjusted]
