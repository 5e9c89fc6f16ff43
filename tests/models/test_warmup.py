import pytest
import torch

import pagtm


def test_warm_up_runs_every_shape_and_plans_the_schedule(vits14):
    with pagtm.patched(vits14, "pagtm", r=0.5):
        times = pagtm.warm_up(vits14, size=(112, 140), batch=(1, 2), runs=2)
        assert set(times) == {(112, 1), (112, 2), (140, 1), (140, 2)}
        assert all(len(t) == 2 and min(t) > 0 for t in times.values())
        ctx = pagtm.context(vits14)
        assert set(ctx._plans) == {64, 100}  # both inputs' merge schedules are planned
        ctx.state = None
        pagtm.warm_up(vits14, 112, 1, runs=1, forward=lambda x: vits14.forward_features(x))
        assert ctx.state is not None  # the given callable ran through the patched model


def test_warm_up_refuses_no_runs(vits14):
    with pytest.raises(ValueError, match="runs must be >= 1"):
        pagtm.warm_up(vits14, runs=0)
