"""The explicit attention path that hands out PAGTM's importance (mean attention received)."""

import pytest
import torch
import torch.nn.functional as F

import pagtm.merging.attention as A


def _qkv(B=5, H=3, N=17, D=8, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    # a permuted view, as the qkv Linear hands them out
    qkv = torch.randn(B, N, 3, H, D, generator=g, dtype=torch.float64).to(dtype).permute(2, 0, 3, 1, 4)
    return qkv[0], qkv[1], qkv[2]


@pytest.mark.parametrize("with_bias", [False, True])
@pytest.mark.parametrize("chunk_bytes", [1, A.EXPLICIT_CHUNK_BYTES])  # one image per chunk, or one chunk
def test_importance_is_the_mean_attention_received(monkeypatch, with_bias, chunk_bytes):
    monkeypatch.setattr(A, "EXPLICIT_CHUNK_BYTES", chunk_bytes)
    q, k, v = _qkv()
    bias = torch.rand(q.shape[0], q.shape[2], dtype=q.dtype) if with_bias else None
    out, extras = A.attention(q, k, v, bias, return_importance=True)
    logits = q @ k.transpose(-2, -1) * q.shape[-1] ** -0.5
    if bias is not None:
        logits = logits + bias[:, None, None, :]
    probs = logits.softmax(-1)
    assert extras.importance.dtype == torch.float64
    torch.testing.assert_close(extras.importance, probs.mean(dim=(1, 2)), rtol=1e-12, atol=1e-14)
    want = F.scaled_dot_product_attention(q, k, v, attn_mask=None if bias is None else bias[:, None, None, :])
    B, H, N, D = q.shape
    torch.testing.assert_close(out, want.transpose(1, 2).reshape(B, N, H * D), rtol=1e-10, atol=1e-12)


def test_bf16_importance_is_float32_and_close():
    q, k, v = _qkv(B=2, H=6, N=200, D=64, dtype=torch.bfloat16)
    _, extras = A.attention(q, k, v, return_importance=True)
    assert extras.importance.dtype == torch.float32
    ref = (q.double() @ k.double().transpose(-2, -1) * 64**-0.5).softmax(-1).mean(dim=(1, 2))
    rel = ((extras.importance.double() - ref).abs() / ref).max().item()
    assert rel < 2e-2, rel  # bf16 logits and probabilities; the sums themselves are float32
    assert abs(extras.importance.sum(dim=1).double().mean().item() - 1.0) < 1e-2  # a distribution over keys


# Every attention path this machine runs, as the compiled graphs call it (bf16 with head size 4 is
# not a packed width: "brgemm" takes the batched path there); each returns the [B, N, H, D] layout
# the fake op declares.
@pytest.mark.parametrize("dtype,head_dim", [(torch.float32, 4), (torch.bfloat16, 4), (torch.bfloat16, 16)])
@pytest.mark.parametrize("path", ["torch", "fused", "per-head", "brgemm", "brgemm-fp32"])
def test_importance_op_for_compile_passes_opcheck(dtype, head_dim, path):
    from pagtm.kernels import attention_unavailable

    why = attention_unavailable(path, dtype)
    if why is not None:
        pytest.skip(why)
    q, k, v = _qkv(B=2, H=2, N=9, D=head_dim, dtype=dtype)
    bias = torch.rand(2, 9)  # [B, N]: one bias per key
    for key_bias in (None, bias):
        torch.library.opcheck(torch.ops.pagtm.attention_importance.default, (q, k, v, 0.5, key_bias, path))
