"""Interleaved timing: each configuration runs the kernels its patch's policy names."""

import torch

import pagtm
from pagtm.bench import Config
from pagtm.bench.throughput import time_configs
from pagtm.kernels import build


def test_unfused_config_runs_without_the_kernel(kernel, monkeypatch):
    ran = []
    real = build._state["ops"]

    class Spy:  # every C++ op a forward calls, with the policy of the model at that moment
        def __getattr__(self, name):
            op = getattr(real, name)
            return lambda *a: ran.append((pagtm.context(model).kernels.request, name)) or op(*a)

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
