"""Reduced precision: bf16 autocast and bf16 weights merge on the same schedule with exact sizes,
and PAGTM's fused importance equals the explicit softmax."""

import pytest
import torch

import pagtm
from pagtm.models import attention as A

from ..conftest import images

METHODS = ["tome", "tofu", "pagtm"]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("mode", ["autocast", "cast"])
def test_bf16_keeps_sizes_exact(vits14, method, mode):
    model = vits14 if mode == "autocast" else pagtm.models.load("dinov2_vits14").to(torch.bfloat16)
    x = images(seed=3, batch=2, size=322)
    pagtm.apply(model, method, r=0.5)
    try:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "autocast"):
            f = model.forward_features(x if mode == "autocast" else x.bfloat16())
        state = pagtm.last_state(model)
    finally:
        pagtm.remove(model)
    assert f["x_norm_patchtokens"].shape == (2, 265, 384)
    assert state.size.dtype == torch.float32 and torch.equal(state.size.sum(1), torch.full((2,), 529.0))
    assert state.tokens_per_layer == [529 - 22 * (i + 1) for i in range(12)]


@pytest.mark.parametrize("masked", [False, True])
def test_flash_importance_equals_explicit_softmax(masked):
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(3, 6, 97, 64, generator=g) for _ in range(3))
    mask = torch.randn(3, 1, 1, 97, generator=g) if masked else None
    out, imp = A._flash_with_importance(q, k, v, 64 ** -0.5, mask)
    ref_out, ref_imp = A._explicit(q, k, v, 64 ** -0.5, mask)
    torch.testing.assert_close(out, ref_out, atol=2e-6, rtol=0)
    torch.testing.assert_close(imp, ref_imp, rtol=1e-5, atol=0)
    assert torch.allclose(imp.sum(1), torch.ones(3))  # each query's probabilities sum to 1


def test_flash_importance_chunks_agree(monkeypatch):
    g = torch.Generator().manual_seed(1)
    q, k, v = (torch.randn(5, 2, 40, 16, generator=g) for _ in range(3))
    _, whole = A._flash_with_importance(q, k, v, 0.25, None)
    monkeypatch.setattr(A, "EXPLICIT_CHUNK_BYTES", 2 * 40 * 40 * 4 * 2)  # two images per chunk
    _, chunked = A._flash_with_importance(q, k, v, 0.25, None)
    torch.testing.assert_close(whole, chunked, rtol=1e-6, atol=0)
