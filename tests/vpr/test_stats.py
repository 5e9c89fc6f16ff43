"""Intervals, the exact McNemar test and the fidelity metrics on hand-made inputs with known answers."""

import math

import numpy as np
import pytest

from pagtm.vpr.stats import bootstrap_ci, descriptor_drift, hits_at_n, mcnemar_exact, top1_agreement


def test_mcnemar_known_values():
    a = np.array([True] * 10 + [False] * 5)
    assert mcnemar_exact(a, a) == 1.0  # no discordant query
    b = np.array([False] * 10 + [False] * 5)
    assert mcnemar_exact(a, b) == pytest.approx(2 * 0.5**10)  # 10 discordant, all one way
    # 6 vs 2 discordant: p = 2 * P(X <= 2), X ~ Bin(8, 1/2) = 2 * (1 + 8 + 28) / 256
    a = np.array([True] * 6 + [False] * 2 + [True] * 5)
    b = np.array([False] * 6 + [True] * 2 + [True] * 5)
    assert mcnemar_exact(a, b) == pytest.approx(2 * 37 / 256)
    assert mcnemar_exact(a, b) == mcnemar_exact(b, a)
    # balanced discordance is as far from significant as it gets
    assert mcnemar_exact(np.array([True, False] * 4), np.array([False, True] * 4)) == 1.0
    with pytest.raises(ValueError, match="same queries"):
        mcnemar_exact(np.ones(3, bool), np.ones(4, bool))


def test_bootstrap_interval():
    assert bootstrap_ci(np.ones(50, bool)) == (100.0, 100.0)
    assert bootstrap_ci(np.zeros(50, bool)) == (0.0, 0.0)
    hits = np.array([True, False] * 100)  # 50% of 200 queries
    lo, hi = bootstrap_ci(hits)
    half = 1.96 * math.sqrt(0.25 / 200) * 100  # normal approximation: +-6.9 points
    assert lo < 50 < hi
    assert abs((hi - lo) / 2 - half) < 1.0
    assert bootstrap_ci(hits) == (lo, hi)  # reproducible: a fixed seed


def test_hits_at_n():
    pred = np.array([[3, 1, 2], [0, 1, 2], [5, 6, 7]])
    pos = [np.array([1]), np.array([0, 2]), np.array([9])]
    hits = hits_at_n(pred, pos, (1, 2, 3))
    assert hits[1].tolist() == [False, True, False]
    assert hits[2].tolist() == [True, True, False]
    assert hits[3].tolist() == [True, True, False]


def test_fidelity_is_exact_at_no_change_and_moves_with_it():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20, 16))
    assert descriptor_drift(d, d) == pytest.approx(0.0, abs=1e-12)
    assert descriptor_drift(d, 3 * d) == pytest.approx(0.0, abs=1e-12)  # scale does not count
    assert descriptor_drift(d, -d) == pytest.approx(2.0)
    assert top1_agreement(np.arange(10), np.arange(10)) == 1.0
    assert top1_agreement(np.arange(10), np.r_[np.arange(5), np.zeros(5, int)]) == pytest.approx(0.5)
