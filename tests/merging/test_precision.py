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


def test_flash_importance_in_bf16_keeps_float32_precision_of_the_log_sum_exp():
    """In bf16 the -L_i / s column is split in three; with one bf16 column instead, the error
    of exp(-L_i) would be up to ~6% (bf16 steps of 0.125 near 20)."""
    g = torch.Generator().manual_seed(2)
    q, k, v = (1.5 * torch.randn(2, 6, 200, 64, generator=g) for _ in range(3))
    _, exact = A._explicit(q, k, v, 64 ** -0.5, None)
    _, got = A._flash_with_importance(q.bfloat16(), k.bfloat16(), v.bfloat16(), 64 ** -0.5, None)
    rel = ((got - exact).abs() / exact).max().item()
    assert rel < 1e-2, rel  # what remains is bf16 rounding of q and k themselves
    split = A._split3(torch.tensor([-163.37, 0.001, 12345.678]), torch.bfloat16)
    torch.testing.assert_close(split.float().sum(-1), torch.tensor([-163.37, 0.001, 12345.678]), rtol=1e-6, atol=0)
