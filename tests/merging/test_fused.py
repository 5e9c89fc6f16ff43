"""The fused softmax + column-sum kernel behind PAGTM's explicit attention (merging/fused.py)."""

import pytest
import torch

import pagtm
import pagtm.merging.attention as A
import pagtm.merging.fused as fused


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
    sums = fused.softmax_colsum_(y, bias)
    assert sums is not None and sums.dtype == torch.float32 and sums.shape == (shape[0], shape[1], shape[3])
    assert y.dtype == dtype
    assert (y.double() - probs).abs().max().item() < p_tol  # in place: the probabilities, rounded to dtype
    want = probs.sum(dim=2)
    assert ((sums.double() - want).abs() / want).max().item() < sum_rel  # summed in float32 before rounding


def test_large_logits_do_not_overflow(kernel):
    x = _logits((1, 2, 40, 70), torch.float32, spread=300.0)
    y = x.clone()
    sums = fused.softmax_colsum_(y)
    assert torch.isfinite(y).all() and torch.isfinite(sums).all()
    torch.testing.assert_close(y, x.softmax(-1), rtol=1e-5, atol=1e-6)


def test_not_applied_where_it_does_not_fit(kernel, monkeypatch):
    x = _logits((1, 2, 5, 5), torch.float32)
    assert fused.softmax_colsum_(x.double()) is None  # float64: the unfused path
    assert fused.softmax_colsum_(x.transpose(-2, -1)) is None  # not contiguous
    assert fused.softmax_colsum_(x.clone().requires_grad_()) is None  # autograd records: unfused
    monkeypatch.setenv(fused.ENV, "0")
    y = x.clone()
    assert fused.softmax_colsum_(y) is None
    assert torch.equal(y, x)  # untouched when not applied


def test_attention_importance_same_fused_or_not(kernel, monkeypatch):
    g = torch.Generator().manual_seed(1)
    qkv = torch.randn(3, 200, 3, 6, 64, generator=g).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]
    bias = torch.rand(3, 200, generator=g).log()
    out_f, ex_f = A.attention(q, k, v, bias, return_importance=True)
    monkeypatch.setenv(fused.ENV, "0")
    out_u, ex_u = A.attention(q, k, v, bias, return_importance=True)
    torch.testing.assert_close(ex_f.importance, ex_u.importance, rtol=1e-5, atol=1e-8)
    torch.testing.assert_close(out_f, out_u, rtol=1e-5, atol=1e-5)


def test_fused_kernel_is_what_a_pagtm_forward_runs(kernel, vits14, monkeypatch):
    """A patched model's explicit attention goes through the kernels (not silently unfused): the
    per-(image, head) attention in float32, the fused softmax under bf16 autocast; in float32 it
    merges exactly the tokens the unfused path merges (real weights: a random ViT attends almost
    uniformly and would hide a wrong softmax)."""
    ran = []
    real_softmax, real_whole = fused.softmax_colsum_, fused.attention_colsum

    def spy_softmax(*args):
        out = real_softmax(*args)
        ran.append(("softmax", out is not None))
        return out

    def spy_whole(*args):
        out = real_whole(*args)
        ran.append(("whole", out is not None))
        return out

    monkeypatch.setattr(fused, "softmax_colsum_", spy_softmax)
    monkeypatch.setattr(fused, "attention_colsum", spy_whole)
    x = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode(), pagtm.patched(vits14, "pagtm", r=0.5):
        out_f = vits14.forward_features(x)["x_norm_patchtokens"]
        assign_f = pagtm.last_state(vits14).assign.clone()
        assert ran and set(ran) == {("whole", True)}, ran  # float32: the whole attention per head
        ran.clear()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            vits14.forward_features(x)
            if fused.brgemm_applies(torch.bfloat16):
                assert ran and set(ran) == {("whole", True)}, ran  # bf16: the brgemm kernel per head
                ran.clear()
                with fused.brgemm_turned_off():
                    vits14.forward_features(x)
                assert ("whole", False) in ran and ("softmax", True) in ran, ran  # batched, fused softmax
            elif fused.brgemm_upcasts(torch.bfloat16):
                assert ran and set(ran) == {("whole", True)}, ran  # bf16 emulated: the float32 kernel on copies
                ran.clear()
                with fused.brgemm_turned_off():
                    vits14.forward_features(x)
                assert ("whole", False) in ran and ("softmax", True) in ran, ran  # batched, fused softmax
            else:
                assert ("softmax", True) in ran and ("whole", True) not in ran, ran  # bf16: the fused softmax
        monkeypatch.setenv(fused.ENV, "0")
        ran.clear()
        out_u = vits14.forward_features(x)["x_norm_patchtokens"]
        assert ran and not any(applied for _, applied in ran)
        assert torch.equal(pagtm.last_state(vits14).assign, assign_f)
    torch.testing.assert_close(out_f, out_u, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-5), (torch.bfloat16, 3e-2)])
@pytest.mark.parametrize("n", [1, 33, 530])
@pytest.mark.parametrize("with_bias", [False, True])
def test_whole_attention_matches_float64(kernel, dtype, tol, n, with_bias):
    g = torch.Generator().manual_seed(n)
    qkv = torch.randn(2, n, 3, 3, 64, generator=g, dtype=torch.float64).permute(2, 0, 3, 1, 4)  # strided views
    q, k, v = (t.to(dtype) for t in qkv)
    bias = torch.rand(2, n, generator=g, dtype=torch.float64).log() if with_bias else None
    probs = (q.double() @ k.double().transpose(-2, -1) * 64**-0.5 + (0 if bias is None else bias[:, None, None, :])).softmax(-1)
    # the op itself in every dtype it takes; fused.attention_colsum sends only float32 to it (bf16
    # goes to the brgemm kernel where it applies, else to the batched path)
    out, sums = torch.ops.pagtm_kernels.attention_colsum(q * 64**-0.5, k, v, bias)
    assert out.shape == (2, n, 3, 64) and sums.dtype == torch.float32
    assert (out.transpose(1, 2).double() - probs @ v.double()).abs().max().item() < tol
    want = probs.sum(dim=2)
    # bf16: the logits themselves are rounded to bf16 by the first matmul (as on the batched path)
    assert ((sums.double() - want).abs() / want).max().item() < (1e-2 if dtype != torch.float32 else 2e-5)
    got = fused.attention_colsum(q, k, v, 64**-0.5, bias)
    if fused.brgemm_applies(dtype) or fused.brgemm_upcasts(dtype):  # the brgemm kernel (tested below);
        assert got is not None and got[0].transpose(1, 2).is_contiguous()  # this one with it turned off
        with fused.brgemm_turned_off():
            got = fused.attention_colsum(q, k, v, 64**-0.5, bias)
    if dtype in fused.WHOLE_ATTENTION_DTYPES:
        torch.testing.assert_close(got[0], out.transpose(1, 2))
        assert got[0].transpose(1, 2).is_contiguous()  # the layout the output projection reads
    else:
        assert got is None  # bf16 without the brgemm kernel: the batched path


def _need_brgemm(dtype):
    if dtype == torch.float32 and not fused.brgemm_applies(dtype):
        pytest.skip("oneDNN's float32 brgemm does not run on this CPU: PAGTM's float32 attention runs "
                    "ATen matmuls per (image, head) there, as tested above")
    if not fused.brgemm_applies(dtype):
        pytest.skip("this CPU does not pack bf16 for oneDNN's brgemm (no AMX/AVX512-BF16): PAGTM's bf16 "
                    "attention runs the float32 kernel on float32 copies there (tested below), or batched")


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


def test_float32_brgemm_attention_is_what_float32_pagtm_runs(kernel):
    _need_brgemm(torch.float32)
    q, k, v = _strided_qkv(3, 200, 6, 64, seed=5, dtype=torch.float32)
    bias = torch.rand(3, 200, generator=torch.Generator().manual_seed(6)).log()
    out_w, ex_w = A.attention(q, k, v, bias, return_importance=True)
    with fused.brgemm_turned_off():  # ATen matmuls per (image, head)
        out_p, ex_p = A.attention(q, k, v, bias, return_importance=True)
    assert out_w.shape == out_p.shape == (3, 200, 6 * 64)
    torch.testing.assert_close(out_w, out_p, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ex_w.importance, ex_p.importance, rtol=1e-5, atol=1e-7)
    assert fused.attention_mode("cpu", torch.float32) == "brgemm"
    assert "fp32 attention in one brgemm kernel" in fused.describe(torch.float32)
    with fused.brgemm_turned_off():
        assert fused.attention_mode("cpu", torch.float32) == "fused"
        assert fused.describe(torch.float32).endswith("fp32 attention per (image, head) (PAGTM_BRGEMM_ATTENTION=0)")
    assert fused.brgemm_applies(torch.float32, head_dim=80)  # float32 is not packed: any head size


def test_brgemm_attention_is_what_bf16_pagtm_runs_and_close_to_batched(brgemm):
    q, k, v = _strided_qkv(3, 200, 6, 64, seed=3)
    bias = torch.rand(3, 200, generator=torch.Generator().manual_seed(4)).log()
    out_w, ex_w = A.attention(q, k, v, bias, return_importance=True)
    with fused.brgemm_turned_off():
        out_b, ex_b = A.attention(q, k, v, bias, return_importance=True)
    assert out_w.shape == out_b.shape == (3, 200, 6 * 64) and out_w.dtype == torch.bfloat16
    assert not torch.equal(out_w, out_b)  # two kernels really ran (they round differently)
    torch.testing.assert_close(out_w.float(), out_b.float(), rtol=0, atol=3e-2)
    torch.testing.assert_close(ex_w.importance, ex_b.importance, rtol=1e-2, atol=1e-5)


def test_attention_mode_names_the_kernel(brgemm):
    assert fused.attention_mode("cpu", torch.bfloat16) == "brgemm"
    assert fused.attention_mode("cuda", torch.bfloat16) == "unfused"
    assert "bf16 attention in one brgemm kernel" in fused.describe(torch.bfloat16)
    assert fused.describe(torch.bfloat16, "cuda") == f"fused kernel ({fused.capability()})"  # not on GPUs
    with fused.brgemm_turned_off():
        assert fused.attention_mode("cpu", torch.bfloat16) == "fused"
        assert fused.describe(torch.bfloat16).endswith("bf16 attention batched (PAGTM_BRGEMM_ATTENTION=0)")
    with fused.turned_off():
        assert fused.attention_mode("cpu", torch.bfloat16) == "unfused"
    assert not fused.brgemm_applies(torch.bfloat16, head_dim=80)  # not a packed width: batched


@pytest.fixture(scope="module")
def upcast(kernel):
    if not fused.brgemm_upcasts(torch.bfloat16):
        pytest.skip("this CPU packs bf16 for oneDNN's brgemm (or runs no float32 brgemm): its bf16 attention "
                    "takes the packed kernel or the batched path, as tested above")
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

    monkeypatch.setitem(fused._state, "ops", Spy())
    out, extras = A.attention(q, k, v, None if bias is None else bias.float(), return_importance=True)
    assert seen == [torch.float32]  # the float32 kernel ran, once, on float32 copies
    assert out.dtype == dtype and out.shape == (2, n, 3 * d)
    want = (probs @ v.double()).transpose(1, 2).reshape(2, n, 3 * d)
    assert (out.double() - want).abs().max().item() < out_tol  # the output's own rounding
    ref = probs.mean(dim=(1, 2))
    assert ((extras.importance.double() - ref).abs() / ref).max().item() < 2e-5  # float32, not the dtype's
    with fused.brgemm_turned_off():  # the batched path instead
        out_b, extras_b = A.attention(q, k, v, None if bias is None else bias.float(), return_importance=True)
    assert seen == [torch.float32] and not torch.equal(extras_b.importance, extras.importance)


def test_attention_mode_names_the_float32_kernel_where_16bit_is_emulated(upcast):
    for dtype, name in ((torch.bfloat16, "bf16"), (torch.float16, "fp16")):
        assert fused.attention_mode("cpu", dtype) == "brgemm-fp32"
        assert fused.attention_mode("cuda", dtype) == "unfused"
        assert f"{name} attention in the fp32 brgemm kernel (this CPU does not pack {name}" in fused.describe(dtype)
        with fused.brgemm_turned_off():
            assert fused.attention_mode("cpu", dtype) == "fused"
            assert fused.describe(dtype).endswith(f"{name} attention batched (PAGTM_BRGEMM_ATTENTION=0)")
    assert not fused.brgemm_upcasts(torch.float32)  # float32 runs the kernel as it is


def test_a_failed_build_warns_once_and_runs_unfused(monkeypatch):
    def no_compiler(verbose):
        raise OSError("c++: not found")

    monkeypatch.setattr(fused, "_state", {"tried": False, "ops": None, "error": None, "build_s": None})
    monkeypatch.setattr(fused, "_build", no_compiler)
    monkeypatch.delenv(fused.ENV, raising=False)
    x = _logits((1, 2, 5, 5), torch.float32)
    with pytest.warns(RuntimeWarning, match=r"could not be built \(OSError: c\+\+: not found\).*pip install ninja"):
        assert fused.softmax_colsum_(x.clone()) is None
    with pytest.raises(RuntimeError, match="PAGTM_FUSED_SOFTMAX=0"):
        fused.load()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once per process, not per block
        assert fused.softmax_colsum_(x.clone()) is None
    q = k = v = x
    _, extras = A.attention(q, k, v, return_importance=True)  # the unfused path, same numbers
    want = (q @ k.transpose(-2, -1) * q.shape[-1] ** -0.5).softmax(-1).mean(dim=(1, 2))
    torch.testing.assert_close(extras.importance, want)


def test_tables_say_which_softmax_ran(kernel, monkeypatch):
    assert fused.describe() == f"fused kernel ({fused.capability()})"
    with fused.turned_off():
        assert fused.describe() == "unfused (PAGTM_FUSED_SOFTMAX=0)"
        assert not fused.applies(torch.zeros(1, 1, 2, 2))
    assert fused.applies(torch.zeros(1, 1, 2, 2))  # restored
    with fused.select_turned_off():
        assert fused.describe().endswith(", pair selection in torch ops (PAGTM_FUSED_SELECT=0)")
    assert "pair selection" not in fused.describe()


def test_not_built_off_linux_and_says_nothing(monkeypatch):
    import sys
    import warnings

    monkeypatch.setattr(fused, "_state", {"tried": False, "ops": None, "error": None, "build_s": None})
    monkeypatch.setattr(sys, "platform", "darwin")
    monkeypatch.delenv(fused.ENV, raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert fused.softmax_colsum_(_logits((1, 1, 3, 3), torch.float32)) is None
    assert fused.status()["error"] == "OSError: built on Linux only, this is darwin"
    assert fused.describe() == "unfused (kernel not built)"


_OTHER_CAPABILITY = """
import sys, torch
import pagtm.merging.fused as fused
fused._build(False, sys.argv[1])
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


@pytest.mark.slow
@pytest.mark.parametrize("cap", _OTHER_CAPS)
def test_builds_and_is_right_for_other_cpu_capabilities(other_capability_builds, cap):
    """The AVX2 and the portable (no vector flags) builds compile and give the same numbers, so a
    user on another x86 CPU gets a working kernel (run here, where AVX512 covers both)."""
    out, err = other_capability_builds[cap].communicate()
    assert other_capability_builds[cap].returncode == 0 and out.strip().endswith("ok"), err[-2000:]
