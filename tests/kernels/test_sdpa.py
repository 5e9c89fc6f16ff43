"""SDPA with keys padded to the CPU flash kernel's multiple in bf16/fp16 (kernels/sdpa.py)."""

import pytest
import torch
import torch.nn.functional as F

import pagtm
import pagtm.kernels.sdpa as sdpa
from pagtm.kernels import resolve


def _qkv(n, dtype, b=2, h=3, d=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, h, n, d, generator=g).to(dtype) for _ in range(3)]


def _reference(q, k, v, bias):
    logits = q.double() @ k.double().transpose(-2, -1) * q.shape[-1] ** -0.5
    if bias is not None:
        logits = logits + bias.double()[:, None, None, :]
    return logits.softmax(-1) @ v.double()


@pytest.fixture
def key_lengths(monkeypatch):
    """Key lengths SDPA is called with, through the module's own F."""
    seen = []
    real = F.scaled_dot_product_attention

    def spy(q, k, v, attn_mask=None, **kw):
        seen.append(k.shape[2])
        return real(q, k, v, attn_mask=attn_mask, **kw)

    monkeypatch.setattr(sdpa.F, "scaled_dot_product_attention", spy)
    return seen


@pytest.mark.parametrize("dtype,tol", [(torch.bfloat16, 2e-2), (torch.float16, 3e-3)])
@pytest.mark.parametrize("n", [1, 37, 398])
@pytest.mark.parametrize("with_bias", [False, True])
def test_padded_keys_give_the_same_attention(dtype, tol, n, with_bias, key_lengths):
    q, k, v = _qkv(n, dtype)
    bias = torch.rand(2, n).log() if with_bias else None
    out = sdpa.attention(q, k, v, bias, pad_keys=True)
    assert key_lengths == [-(-n // 16) * 16]  # padded: the padding rows got weight 0, not a share
    assert out.shape == q.shape and out.dtype == dtype
    assert (out.double() - _reference(q, k, v, bias)).abs().max().item() < tol
    plain = sdpa.attention(q, k, v, bias)
    assert key_lengths[-1] == n
    assert (out.double() - plain.double()).abs().max().item() < tol


def test_the_policy_pads_reduced_precision_on_the_cpu_only(key_lengths, monkeypatch):
    policy = resolve({"plain": "sdpa"}, needs_attention=False, needs_select=False)  # merged blocks on SDPA
    for dtype in (torch.float32, torch.bfloat16):
        sdpa.attention(*_qkv(37, dtype), None, policy.pads_keys(dtype))
    sdpa.attention(*_qkv(48, torch.bfloat16), None, True)  # on the multiple already
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
    sdpa.attention(*_qkv(37, torch.bfloat16), None, True)  # exported graphs run other runtimes' kernels
    assert key_lengths == [37, 48, 48, 37]
    assert policy.key(torch.float32)["pad_keys"] is None and policy.key(torch.bfloat16)["pad_keys"] == "padded"
    assert not resolve("auto", "cuda", False, False).pads_keys(torch.bfloat16)
    assert "SDPA keys padded to a multiple of 16" in policy.describe(torch.bfloat16)
    assert "SDPA keys" not in policy.describe(torch.float32)
    explicit = resolve({"plain": "explicit"}, needs_attention=False, needs_select=False)
    assert explicit.key(torch.bfloat16)["pad_keys"] is None  # no SDPA call left in merged blocks
    assert explicit.key(torch.bfloat16, plain=False)["pad_keys"] == "padded"  # a compiled graph runs SDPA
    monkeypatch.setenv("PAGTM_KERNELS", "plain=sdpa,pad_keys=off")  # the default off
    off = resolve(None, needs_attention=False, needs_select=False)  # the default request: the variable
    assert not off.pads_keys(torch.bfloat16) and off.key(torch.bfloat16)["pad_keys"] == "unpadded"
    assert "SDPA keys unpadded" in off.describe(torch.bfloat16)
    assert resolve({"pad_keys": True}, needs_attention=False, needs_select=False).pads_keys(torch.bfloat16)


@pytest.mark.parametrize("method", ["tome", "pagtm"])
def test_a_merged_bf16_forward_pads_its_merging_blocks(vits14, method, key_lengths):
    """Under bf16 autocast every SDPA call of a merged ViT-S sees a key count that is a multiple
    of 16 (ToMe: proportional attention's bias and the padding in one mask; PAGTM: its blocks
    without importance; ``plain="sdpa"``, as "auto" takes it where no brgemm kernel runs), and
    the features match the unpadded run to bf16 rounding."""
    x = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode(), pagtm.patched(vits14, method, r=0.5, kernels={"plain": "sdpa"}), \
            torch.autocast("cpu", dtype=torch.bfloat16):
        padded = vits14.forward_features(x)["x_norm_clstoken"].float()
        tokens = [t + 1 for t in pagtm.last_state(vits14).tokens_per_layer]
        assert key_lengths and all(n % 16 == 0 for n in key_lengths), key_lengths
        assert any(n % 16 for n in tokens)  # the schedule does visit counts off the multiple
    with torch.inference_mode(), pagtm.patched(vits14, method, r=0.5, kernels={"plain": "sdpa", "pad_keys": False}), \
            torch.autocast("cpu", dtype=torch.bfloat16):
        plain = vits14.forward_features(x)["x_norm_clstoken"].float()
    assert F.cosine_similarity(padded, plain).min().item() > 0.999

