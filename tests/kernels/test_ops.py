"""pagtm's C++ kernels against float64 references (pagtm/kernels/ops.py, csrc/), each called
directly; which path a patched model runs is tests/kernels/test_paths.py's subject."""

import pytest
import torch

import pagtm.kernels.build as build
import pagtm.merging.attention as A
from pagtm.kernels import ops
from pagtm.kernels.policy import attention_unavailable


def _logits(shape, dtype, seed=0, spread=4.0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(*shape, generator=g, dtype=torch.float64) * spread).to(dtype)


@pytest.mark.parametrize("dtype,p_tol,sum_rel", [(torch.float32, 2e-6, 2e-5), (torch.bfloat16, 4e-3, 5e-4),
                                                 (torch.float16, 1e-3, 5e-4)])
# rows whose length leaves every kind of tail after whole 32-element steps: none, under one
# 16-lane vector, exactly one, one and a bit (the masked tail step of softmax_row)
@pytest.mark.parametrize("shape", [(2, 3, 530, 530), (1, 2, 7, 13), (2, 1, 33, 64), (1, 1, 1, 1),
                                   (1, 2, 5, 47), (1, 2, 5, 48), (1, 2, 5, 49), (1, 1, 3, 63), (1, 1, 3, 400)])
@pytest.mark.parametrize("with_bias", [False, True])
def test_softmax_and_column_sums_match_float64(kernel, dtype, p_tol, sum_rel, shape, with_bias):
    x = _logits(shape, dtype)
    bias = torch.rand(shape[0], shape[3], dtype=torch.float64).log() if with_bias else None
    ref = x.double() + (0 if bias is None else bias[:, None, None, :])
    probs = ref.softmax(-1)
    y = x.clone()
    sums = ops.softmax_colsum_(y, bias)
    assert sums.dtype == torch.float32 and sums.shape == (shape[0], shape[1], shape[3])
    assert y.dtype == dtype
    assert (y.double() - probs).abs().max().item() < p_tol  # in place: the probabilities, rounded to dtype
    want = probs.sum(dim=2)
    assert ((sums.double() - want).abs() / want).max().item() < sum_rel  # summed in float32 before rounding


def test_large_logits_do_not_overflow(kernel):
    x = _logits((1, 2, 40, 70), torch.float32, spread=300.0)
    y = x.clone()
    sums = ops.softmax_colsum_(y)
    assert torch.isfinite(y).all() and torch.isfinite(sums).all()
    torch.testing.assert_close(y, x.softmax(-1), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-5), (torch.bfloat16, 3e-2)])
@pytest.mark.parametrize("n", [1, 33, 530])
@pytest.mark.parametrize("with_bias", [False, True])
def test_whole_attention_matches_float64(kernel, dtype, tol, n, with_bias):
    g = torch.Generator().manual_seed(n)
    qkv = torch.randn(2, n, 3, 3, 64, generator=g, dtype=torch.float64).permute(2, 0, 3, 1, 4)  # strided views
    q, k, v = (t.to(dtype) for t in qkv)
    bias = torch.rand(2, n, generator=g, dtype=torch.float64).log() if with_bias else None
    probs = (q.double() @ k.double().transpose(-2, -1) * 64**-0.5 + (0 if bias is None else bias[:, None, None, :])).softmax(-1)
    # the op itself in every dtype it takes; the policy's "per-head" sends only float32 to it
    out, sums = torch.ops.pagtm_kernels.attention_colsum(q * 64**-0.5, k, v, bias)
    assert out.shape == (2, n, 3, 64) and sums.dtype == torch.float32
    assert (out.transpose(1, 2).double() - probs @ v.double()).abs().max().item() < tol
    want = probs.sum(dim=2)
    # bf16: the logits themselves are rounded to bf16 by the first matmul (as on the batched path)
    assert ((sums.double() - want).abs() / want).max().item() < (1e-2 if dtype != torch.float32 else 2e-5)
    if dtype == torch.float32:  # the only dtype the policy sends to it ("per-head")
        got = ops.attention_per_head(q, k, v, 64**-0.5, bias)
        torch.testing.assert_close(got[0], out.transpose(1, 2))
        assert got[0].transpose(1, 2).is_contiguous()  # the layout the output projection reads


def _need_brgemm(dtype):
    why = attention_unavailable("brgemm", dtype)
    if why is not None:
        pytest.skip(f"brgemm {dtype}: {why}")


@pytest.fixture(scope="module")
def brgemm(kernel):
    _need_brgemm(torch.bfloat16)
    return kernel


def _strided_qkv(b, n, heads, d, seed, dtype=torch.bfloat16):
    g = torch.Generator().manual_seed(seed)
    qkv = torch.randn(b, n, 3, heads, d, generator=g, dtype=torch.float64).to(dtype).permute(2, 0, 3, 1, 4)
    return qkv[0], qkv[1], qkv[2]  # [B, H, N, D] views of one [B, N, 3, H, D] tensor, as the qkv Linear gives


# token counts around every block edge of the kernel: one key block of 32 (31, 32, 33), one query
# block of 64 (63, 65), a value chunk of 512 (511, 513), and counts a ViT-S/14 at 322 px walks;
# DINOv2's head size 64 at all of them, the other packed widths at a block tail and at 530; in
# float32 (nothing packed) also head sizes no 16-bit packing takes
@pytest.mark.parametrize("dtype,n,d", [(dt, n, 64) for dt in (torch.bfloat16, torch.float32)
                                       for n in (1, 2, 31, 32, 33, 63, 65, 264, 508, 511, 513, 530, 1100)]
                         + [(dt, n, d) for dt in (torch.bfloat16, torch.float32) for d in (48, 16) for n in (33, 530)]
                         + [(torch.float32, n, d) for d in (80, 40) for n in (33, 530)])
@pytest.mark.parametrize("with_bias", [False, True])
def test_brgemm_attention_matches_float64(kernel, dtype, n, d, with_bias):
    _need_brgemm(dtype)
    q, k, v = _strided_qkv(2, n, 3, d, seed=n + d, dtype=dtype)
    g = torch.Generator().manual_seed(7)
    bias = torch.rand(2, n, generator=g, dtype=torch.float64).log() if with_bias else None
    scale = d**-0.5
    probs = (q.double() @ k.double().transpose(-2, -1) * scale + (0 if bias is None else bias[:, None, None, :])).softmax(-1)
    out, sums = torch.ops.pagtm_kernels.attention_colsum_brgemm(q, k, v, bias, scale)
    assert out.shape == (2, n, 3, d) and out.dtype == dtype and sums.dtype == torch.float32
    # bf16: the probabilities and the output are rounded to bf16
    tol = 2e-5 if dtype == torch.float32 else 2e-2
    assert (out.transpose(1, 2).double() - probs @ v.double()).abs().max().item() < tol
    want = probs.sum(dim=2)
    # float32 logits in both (the bf16 batched path rounds them to bf16 and is only within 1e-2 here)
    assert ((sums.double() - want).abs() / want).max().item() < (2e-5 if dtype == torch.float32 else 1e-3)


def test_float32_brgemm_attention_equals_per_head(kernel):
    _need_brgemm(torch.float32)
    q, k, v = _strided_qkv(3, 200, 6, 64, seed=5, dtype=torch.float32)
    bias = torch.rand(3, 200, generator=torch.Generator().manual_seed(6)).log()
    out_w, imp_w = A.explicit_attention(q, k, v, 64**-0.5, bias, "brgemm")
    out_p, imp_p = A.explicit_attention(q, k, v, 64**-0.5, bias, "per-head")
    assert out_w.shape == out_p.shape == (3, 6, 200, 64)
    torch.testing.assert_close(out_w, out_p, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(imp_w, imp_p, rtol=1e-5, atol=1e-7)


def test_bf16_brgemm_attention_is_close_to_batched(brgemm):
    q, k, v = _strided_qkv(3, 200, 6, 64, seed=3)
    bias = torch.rand(3, 200, generator=torch.Generator().manual_seed(4)).log()
    out_w, imp_w = A.explicit_attention(q, k, v, 64**-0.5, bias, "brgemm")
    out_b, imp_b = A.explicit_attention(q, k, v, 64**-0.5, bias, "fused")
    assert out_w.shape == out_b.shape == (3, 6, 200, 64) and out_w.dtype == torch.bfloat16
    assert not torch.equal(out_w, out_b)  # two kernels really ran (they round differently)
    torch.testing.assert_close(out_w.float(), out_b.float(), rtol=0, atol=3e-2)
    torch.testing.assert_close(imp_w, imp_b, rtol=1e-2, atol=1e-5)


@pytest.fixture(scope="module")
def upcast(kernel):
    why = attention_unavailable("brgemm-fp32", torch.bfloat16)
    if why is not None:
        pytest.skip(f"brgemm-fp32: {why}")
    return kernel


@pytest.mark.parametrize("dtype,out_tol", [(torch.bfloat16, 2e-2), (torch.float16, 3e-3)])
@pytest.mark.parametrize("n,d", [(33, 64), (530, 64), (200, 80)])
@pytest.mark.parametrize("with_bias", [False, True])
def test_emulated_16bit_attention_runs_the_float32_kernel(upcast, monkeypatch, dtype, out_tol, n, d, with_bias):
    """Where the CPU emulates bf16/fp16, PAGTM's attention runs the float32 brgemm kernel on exact
    float32 copies: only the output is rounded to the dtype, the importance is float32-accurate
    (the batched path rounds logits and probabilities to the dtype)."""
    q, k, v = _strided_qkv(2, n, 3, d, seed=n + d, dtype=dtype)
    bias = torch.rand(2, n, generator=torch.Generator().manual_seed(8), dtype=torch.float64).log() if with_bias else None
    scale = d**-0.5
    probs = (q.double() @ k.double().transpose(-2, -1) * scale + (0 if bias is None else bias[:, None, None, :])).softmax(-1)
    seen = []
    real = torch.ops.pagtm_kernels.attention_colsum_brgemm

    class Spy:  # torch.ops namespaces take no monkeypatching of their ops: wrap the namespace
        def __getattr__(self, name):
            if name != "attention_colsum_brgemm":
                return getattr(torch.ops.pagtm_kernels, name)
            return lambda *a: seen.append(a[0].dtype) or real(*a)

    monkeypatch.setitem(build._state, "ops", Spy())
    key_bias = None if bias is None else bias.float()
    out, importance = A.explicit_attention(q, k, v, scale, key_bias, "brgemm-fp32")
    assert seen == [torch.float32]  # the float32 kernel ran, once, on float32 copies
    assert out.dtype == dtype and out.shape == (2, 3, n, d)
    want = probs @ v.double()
    assert (out.double() - want).abs().max().item() < out_tol  # the output's own rounding
    ref = probs.mean(dim=(1, 2))
    assert ((importance.double() - ref).abs() / ref).max().item() < 2e-5  # float32, not the dtype's
    _, importance_b = A.explicit_attention(q, k, v, scale, key_bias, "fused")  # the batched path instead
    assert seen == [torch.float32] and not torch.equal(importance_b, importance)


_OTHER_CAPABILITY = """
import sys, torch
import pagtm.kernels.build as build
build._build(False, sys.argv[1])
x = torch.randn(2, 3, 40, 45, dtype=torch.float64)
y = x.float().clone()
sums = torch.ops.pagtm_kernels.softmax_colsum_(y.view(6, 40, 45), None, 3).view(2, 3, 45)
assert (y.double() - x.softmax(-1)).abs().max() < 2e-6
assert ((sums.double() - x.softmax(-1).sum(2)).abs() / x.softmax(-1).sum(2)).max() < 2e-5
q, k, v = torch.randn(3, 2, 3, 37, 16, dtype=torch.float64).unbind(0)
out, colsum = torch.ops.pagtm_kernels.attention_colsum(q.float() * 0.25, k.float(), v.float(), None)
probs = (q @ k.transpose(-2, -1) * 0.25).softmax(-1)
assert (out.transpose(1, 2).double() - probs @ v).abs().max() < 1e-5
cos = torch.randn(2, 37, 29).round()  # integers: ties, resolved as max resolves them
pos = torch.stack([torch.randperm(100)[:66] for _ in range(2)])
best, arg = torch.ops.pagtm_kernels.pair_best(cos, pos[:, :37], pos[:, 37:], 10, None, 1.0, 0.0, 1e-6)
assert torch.equal(best, cos.max(-1).values) and torch.equal(arg, cos.max(-1).indices)
rs, cs, rd, cd = pos[:, :37, None] // 10, pos[:, :37, None] % 10, pos[:, None, 37:] // 10, pos[:, None, 37:] % 10
d = ((rs - rd).double() ** 2 + (cs - cd).double() ** 2).sqrt()
lo, hi = d.amin(dim=(1, 2), keepdim=True), d.amax(dim=(1, 2), keepdim=True)
best, arg = torch.ops.pagtm_kernels.pair_best(cos, pos[:, :37], pos[:, 37:], 10, None, 0.6, 0.2, 1e-6)
assert (best.double() - (0.6 * cos.double() - 0.2 * d / (hi - lo + 1e-6)).amax(-1)).abs().max() < 1e-5
print("ok")
"""


_OTHER_CAPS = ("AVX2", "DEFAULT")


@pytest.fixture(scope="module")
def other_capability_builds(kernel, tmp_path_factory):
    """Both builds at once: each compile is one single-threaded g++, so two cores halve the wait."""
    import os
    import subprocess
    import sys

    procs = {}
    for cap in _OTHER_CAPS:
        env = dict(os.environ, TORCH_EXTENSIONS_DIR=str(tmp_path_factory.mktemp(cap)))  # never the user's cache
        procs[cap] = subprocess.Popen([sys.executable, "-c", _OTHER_CAPABILITY, cap], env=env, text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    yield procs
    for proc in procs.values():
        proc.kill()


@pytest.mark.build
@pytest.mark.parametrize("cap", _OTHER_CAPS)
def test_builds_and_is_right_for_other_cpu_capabilities(other_capability_builds, cap):
    """The AVX2 and the portable (no vector flags) builds compile and give the same numbers, so a
    user on another x86 CPU gets a working kernel (run here, where AVX512 covers both)."""
    out, err = other_capability_builds[cap].communicate()
    assert other_capability_builds[cap].returncode == 0 and out.strip().endswith("ok"), err[-2000:]


@pytest.mark.parametrize("batch,n,m", [(1, 529, 22), (3, 64, 31), (2, 9, 1), (1, 2, 1)])
def test_cosine_pairs_and_head_mean_equal_the_torch_ops(kernel, batch, n, m):
    """The key-cosine matching and the keys' head mean in C++ give the torch ops' exact pairs and
    numbers, exact ties (identical keys, as saturated sky patches have) and a NaN row included."""
    from pagtm.merging.base import cosine_scores
    from pagtm.merging.matching import select_pairs, split_candidates

    g = torch.Generator().manual_seed(n)
    qkv = torch.randn(batch, n + 1, 3 * 4 * 16, generator=g)
    k = qkv.reshape(batch, n + 1, 3, 4, 16).permute(2, 0, 3, 1, 4)[1]  # a strided view, as attention has it
    assert torch.equal(ops.head_mean(k), k.mean(dim=1))
    keys = k.mean(dim=1)[:, 1:]
    if n > 8:
        keys[:, 3] = keys[:, 5]  # exact ties among destinations and among sources
        keys[:, 4] = keys[:, 6]
        keys[-1, 7] = float("nan")
    src_idx, dst_idx = split_candidates(n, batch, "cpu")
    src_pick, dst_pick = select_pairs(cosine_scores(keys, src_idx, dst_idx), m)
    src, dst = ops.cosine_pairs(keys, src_idx, dst_idx, m)
    assert torch.equal(src, src_idx.gather(1, src_pick)) and torch.equal(dst, dst_idx.gather(1, dst_pick))


def test_cosine_pairs_refuses_indices_outside_the_tokens(kernel):
    keys = torch.randn(1, 6, 8)
    with pytest.raises(RuntimeError, match="outside 0..5"):
        ops.cosine_pairs(keys, torch.tensor([[1, 9]]), torch.tensor([[0, 2]]), 1)
