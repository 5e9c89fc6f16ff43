"""Interleaved timing: each configuration runs the kernels its patch's policy names."""

import torch

import pagtm
from pagtm.bench import Config
from pagtm.bench.throughput import time_configs
from pagtm.kernels import build


def test_unfused_config_runs_without_the_kernel(kernel, monkeypatch):
    ran = []
    real = build._state["ops"]

    def request():  # the policy of the model at that moment (None: not patched, e.g. a CPU probe of resolve)
        ctx = pagtm.context(model)
        return None if ctx is None else ctx.kernels.request

    class Spy:  # every C++ op called, with that policy
        def __getattr__(self, name):
            op = getattr(real, name)
            return lambda *a: ran.append((request(), name)) or op(*a)

    model = pagtm.models.create_model("dinov2_vits14", depth=4).eval()
    configs = [Config("none", 0.0), Config("pagtm", 0.5),
               Config("pagtm", 0.5, kernels={"attention": "torch"}, variant="unfused")]
    assert [c.label for c in configs] == ["none", "pagtm@0.5", "pagtm@0.5,unfused"]
    monkeypatch.setitem(build._state, "ops", Spy())
    timings = time_configs(model, configs, torch.randn(1, 3, 56, 56), repeats=1)
    assert set(timings) == {"none", "pagtm@0.5", "pagtm@0.5,unfused"}
    attention = {"attention_colsum", "attention_colsum_brgemm", "softmax_colsum_"}
    assert any(req == "auto" and name in attention for req, name in ran)  # the default ran a C++ attention
    assert not any(req == "attention=torch" and name in attention for req, name in ran)  # the unfused one did not


def test_median_interval_is_the_binomial_order_statistics():
    import math
    import random

    import pytest

    from pagtm.bench.throughput import Timing, median_interval, median_interval_or_none

    assert median_interval(list(range(1, 61))) == (22, 39)  # the tabulated ranks for n = 60 at 95%
    assert median_interval(list(range(1, 7))) == (1, 6)  # n = 6: only the extremes (96.9%)
    with pytest.raises(ValueError, match="at least 6 values"):
        median_interval([1.0, 2.0, 3.0])
    assert median_interval_or_none([1.0, 2.0, 3.0]) is None  # what tables print "-" for
    assert median_interval_or_none(list(range(1, 7))) == (1, 6)
    # what it promises: the true median lies inside in about 95% of samples (here a skewed law)
    rng = random.Random(0)
    truth = math.log(2)  # the median of an exponential of rate 1
    inside = sum(lo <= truth <= hi for lo, hi in
                 (median_interval([rng.expovariate(1.0) for _ in range(40)]) for _ in range(2000)))
    assert 0.93 <= inside / 2000 <= 0.985
    t = Timing(seconds=[1.0, 2.0, 1.0, 2.0, 1.0, 2.0], batch=1, baseline_seconds=[2.0] * 6)
    assert t.ratios_adjacent == [2.0, 1.0, 2.0, 1.0, 2.0, 1.0]
    assert t.speedup_interval() == (1.0, 2.0)
    assert Timing(seconds=[1.0] * 6, batch=1).speedup_interval() is None
