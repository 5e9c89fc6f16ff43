"""Evidence for a comparison: intervals, paired tests and ground-truth-free fidelity.

With 200 queries one query moves Recall@1 by 0.5 points, so a table needs to say which
differences are real: a percentile bootstrap over queries for each Recall@N, an exact McNemar
test on the per-query hits of two configurations evaluated on the same queries, and two
measures of how far a reduced model is from the unreduced one that need no ground truth.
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
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def descriptor_drift(reference: np.ndarray, reduced: np.ndarray) -> float:
    """Mean 1 - cosine between each image's reduced and unreduced descriptor (0: unchanged)."""
    reference, reduced = np.asarray(reference, np.float64), np.asarray(reduced, np.float64)
    r = reference / np.maximum(np.linalg.norm(reference, axis=1, keepdims=True), 1e-12)
    d = reduced / np.maximum(np.linalg.norm(reduced, axis=1, keepdims=True), 1e-12)
    return float(np.mean(np.clip(1.0 - np.sum(r * d, axis=1), 0.0, 2.0)))  # clip: rounding below 0


def top1_agreement(reference_top1: np.ndarray, reduced_top1: np.ndarray) -> float:
    """Share of queries whose top-1 database match is the unreduced model's (1: identical)."""
    reference_top1, reduced_top1 = np.asarray(reference_top1), np.asarray(reduced_top1)
    return float(np.mean(reference_top1 == reduced_top1))
