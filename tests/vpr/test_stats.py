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


def test_mcnemar_with_thousands_of_discordant_queries():
    """Beyond 1,023 discordant queries (2**n overflows a float) the exact p still comes out: it
    equals the binomial tail summed in log space, and a very lopsided split gives p < 1e-300 (0.0: below
    the smallest float)."""
    def log_space(n10, n01):
        n, k = n10 + n01, min(n10, n01)
        logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2) for i in range(k + 1)]
        top = max(logs)
        return min(1.0, 2 * math.exp(top) * sum(math.exp(v - top) for v in logs))

    for n10, n01 in ((1600, 1400), (1100, 1000), (900, 1300)):
        a = np.array([True] * n10 + [False] * n01)
        assert mcnemar_exact(a, ~a) == pytest.approx(log_space(n10, n01), rel=1e-9)
    a = np.array([True] * 1200 + [False] * 10)
    assert 0 <= mcnemar_exact(a, ~a) < 1e-300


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


def test_holm_against_a_hand_computed_case():
    from pagtm.vpr.stats import holm

    # sorted: 0.005 x4 = 0.02, 0.01 x3 = 0.03, 0.03 x2 = 0.06, 0.04 x1 = 0.04 -> kept monotone: 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])  # 0.5 x 2 capped at 1; 0.9 raised to it (monotone)
    assert holm([]) == [] and holm([0.2]) == [0.2]
    # three raw p < 0.05, one survives: the correction changes the answer
    raw = [0.001, 0.02, 0.04, 0.3]
    assert [p < 0.05 for p in holm(raw)] == [True, False, False, False]


def test_wilcoxon_signed_rank_on_constructed_cases():
    from pagtm.vpr.stats import wilcoxon_signed_rank

    a = np.linspace(0.0, 1.0, 50)
    assert wilcoxon_signed_rank(a, a) == 1.0  # every pair equal: dropped, nothing to test
    # 10 pairs, all differences positive with distinct sizes: W+ = 55, mean 27.5, var 96.25
    x, y = np.arange(1, 11) / 10 + 1.0, np.ones(10)
    z = (55 - 27.5 - 0.5) / math.sqrt(96.25)
    assert wilcoxon_signed_rank(x, y) == pytest.approx(math.erfc(z / math.sqrt(2)))
    assert wilcoxon_signed_rank(x, y) == wilcoxon_signed_rank(y, x)
    # symmetric differences: no evidence either way
    assert wilcoxon_signed_rank(np.array([1.0, -1.0, 2.0, -2.0]), np.zeros(4)) == pytest.approx(1.0)
    # a consistent shift on a thousand images is found; noise around zero is not
    rng = np.random.default_rng(0)
    base = rng.random(1000)
    assert wilcoxon_signed_rank(base + 0.01 + 0.05 * rng.standard_normal(1000), base) < 1e-6
    assert wilcoxon_signed_rank(base + 0.05 * rng.standard_normal(1000), base) > 0.01


def test_fidelity_tests_on_a_constructed_case():
    """Two reduced rows over the same 400 images: B drifts more on every image and agrees less;
    the tests find both, Holm-corrected, and a row identical to A is not different."""
    from pagtm.vpr.evaluate import Result, paired_tests

    rng = np.random.default_rng(1)

    def row(label, drift, agree):
        hits = {1: rng.random(200) < 0.5}
        res = Result("tome", 0.5, {}, {"gem": {1: 50.0}}, 0.0, label)
        res.hits, res.ci95 = {"gem": hits}, {"gem": {1: (40.0, 60.0)}}
        res.drift_images, res.agreement = {"gem": drift}, {"gem": agree}
        res.drift, res.top1_agreement = {"gem": float(drift.mean())}, {"gem": float(agree.mean())}
        return res

    d = rng.random(400) * 0.1
    agree = rng.random(200) < 0.9
    worse = agree & (rng.random(200) < 0.6)
    rows = [row("A", d, agree), row("B", d + 0.02, worse), row("A again", d.copy(), agree.copy())]
    tests = paired_tests(rows, ["gem"])
    fid = {(t["family"], t["a"], t["b"]): t for t in tests if t["family"] != "recall"}
    assert fid[("drift", "A", "B")]["significant"] and fid[("agreement", "A", "B")]["significant"]
    assert fid[("drift", "A", "A again")]["p"] == 1.0 and not fid[("agreement", "A", "A again")]["significant"]
    assert {t["family_size"] for t in fid.values()} == {3} and fid[("drift", "A", "B")]["n"] == 400
    for t in fid.values():
        assert t["p_holm"] == pytest.approx(min(1.0, t["p_holm"])) and t["p_holm"] >= t["p"]
