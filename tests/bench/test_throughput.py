"""Interleaved timing: an unfused PAGTM configuration really runs without the fused kernel."""

import torch

import pagtm
from pagtm.bench import Config
from pagtm.bench.throughput import time_configs
from pagtm.merging import fused


def test_unfused_config_runs_without_the_kernel(monkeypatch):
    ran = []

    def spy(real):
        def call(*args):
            out = real(*args)
            ran.append((fused.enabled(), out is not None))
            return out
        return call

    # float32: the whole attention per head; the fused softmax is the fallback behind it
    monkeypatch.setattr(fused, "attention_colsum", spy(fused.attention_colsum))
    monkeypatch.setattr(fused, "softmax_colsum_", spy(fused.softmax_colsum_))
    model = pagtm.models.create_model("dinov2_vits14", depth=4).eval()
    configs = [Config("none", 0.0), Config("pagtm", 0.5), Config("pagtm", 0.5, fused=False)]
    assert [c.label for c in configs] == ["none", "pagtm@0.5", "pagtm@0.5,unfused"]
    timings = time_configs(model, configs, torch.randn(1, 3, 56, 56), repeats=1)
    assert set(timings) == {"none", "pagtm@0.5", "pagtm@0.5,unfused"}
    assert (False, False) in ran  # the unfused configuration turned the kernel off
    assert fused.enabled()  # and back on afterwards
    if fused.status()["available"]:
        assert (True, True) in ran  # the other one ran it
