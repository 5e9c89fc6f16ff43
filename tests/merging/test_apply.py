"""pagtm.apply on real DINOv2 weights: our ViT and facebookresearch/dinov2's class."""

import pytest
import torch
from torch import nn

import pagtm
from pagtm.merging import removals_per_layer
from tests.conftest import images

METHODS = list(pagtm.merging.METHODS)


@pytest.fixture()
def ours(vits14):
    yield vits14
    pagtm.remove(vits14)


@pytest.fixture()
def upstream(upstream_vits14):
    yield upstream_vits14
    pagtm.remove(upstream_vits14)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("which", ["ours", "upstream"])
def test_r0_reproduces_unpatched(method, which, request):
    model = request.getfixturevalue(which)
    x = images(seed=4, size=224)
    with torch.no_grad():
        ref = model.forward_features(x)
        pagtm.apply(model, method, r=0.0)
        got = model.forward_features(x)
    for key in ("x_norm_clstoken", "x_norm_patchtokens"):  # the bypass branch: bit for bit
        assert torch.equal(got[key], ref[key])


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("which", ["ours", "upstream"])
def test_r0_through_the_merge_path(method, which, request, monkeypatch):
    """The general block path (pagtm's attention call, no reduction as m = 0) with every token
    of size 1 computes what the unpatched block does: not only the bypass branch is right."""
    from pagtm.merging import patch as patch_mod
    from pagtm.merging.state import TokenState

    model = request.getfixturevalue(which)
    x = images(seed=4, size=224)
    start = TokenState.start

    def merged_start(*a, **k):  # pretend a merge happened: the bypass never applies
        state = start(*a, **k)
        state.merged = True
        return state

    calls = []
    real_attend = patch_mod.attention
    monkeypatch.setattr(TokenState, "start", staticmethod(merged_start))
    monkeypatch.setattr(patch_mod, "attention", lambda *a, **k: calls.append(1) or real_attend(*a, **k))
    with torch.no_grad():
        ref = model.forward_features(x)
        pagtm.apply(model, method, r=0.0)
        got = model.forward_features(x)
    assert len(calls) == 12  # every block went through the merge path
    for key in ("x_norm_clstoken", "x_norm_patchtokens"):
        assert (got[key] - ref[key]).abs().max() <= 5e-5  # SDPA vs upstream attention: float rounding


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("r", [0.3, 0.5, 0.7])
def test_schedule_sizes_and_prefix(ours, method, r):
    x = images(seed=5, size=322)
    pagtm.apply(ours, method, r=r, record=True)
    with torch.no_grad():
        f = ours.forward_features(x)
    state = pagtm.last_state(ours)
    N, L = 529, 12
    m = (int(N * r)) // L
    assert state.tokens_per_layer == [N - m * (i + 1) for i in range(L)]
    assert f["x_norm_patchtokens"].shape == (2, N - m * L, 384)
    assert f["x_prenorm"].shape[1] == 1 + N - m * L  # CLS survives
    assert torch.equal(state.size.sum(1), torch.full((2,), float(N)))
    assert state.assign.shape == (2, N) and int(state.assign.max()) == N - m * L - 1
    # every original patch belongs to exactly the token whose size counts it
    counts = torch.stack([torch.bincount(a, minlength=N - m * L) for a in state.assign]).float()
    assert torch.equal(counts, state.size)
    if method == "pagtm":
        k = int((1 - r) * int(0.2 * N))
        for rec in state.history:
            if rec["layer"] <= 2:
                assert rec["protected"] is None and rec["importance"] is None
            else:
                prot = rec["protected"]
                assert prot.sum(1).tolist() == [k, k]
                merged = torch.zeros_like(prot).scatter(1, rec["src"], True).scatter(1, rec["dst"], True)
                assert not (merged & prot).any()


def test_unmerge_to_grid(ours):
    pagtm.apply(ours, "pagtm", r=0.5)
    with torch.no_grad():
        f = ours.forward_features(images(seed=6, size=322))
    state = pagtm.last_state(ours)
    tokens = f["x_norm_patchtokens"]
    full = pagtm.unmerge(tokens, state.assign)
    assert full.shape == (2, 529, 384)
    for b in range(2):
        for p in (0, 100, 528):
            assert torch.equal(full[b, p], tokens[b, state.assign[b, p]])
    grid = pagtm.unmerge_to_grid(tokens, state)
    assert grid.shape == (2, 384, 23, 23)
    assert torch.equal(grid[1, :, 4, 7], full[1, 4 * 23 + 7])


@pytest.mark.parametrize("method", METHODS)
def test_batched_equals_one_by_one(ours, method):
    x = images(seed=7, batch=3, size=224)
    pagtm.apply(ours, method, r=0.5)
    with torch.no_grad():
        batched = ours.forward_features(x)["x_norm_patchtokens"]
        assign = pagtm.last_state(ours).assign.clone()
        for b in range(3):
            single = ours.forward_features(x[b : b + 1])["x_norm_patchtokens"]
            assert (single[0] - batched[b]).abs().max() <= 1e-4
            assert torch.equal(pagtm.last_state(ours).assign[0], assign[b])


@pytest.mark.parametrize("method", METHODS)
def test_upstream_class_matches_ours_when_patched(method, upstream, vits14_dinov2_interp):
    x = images(seed=8, size=322)
    try:
        pagtm.apply(upstream, method, r=0.5)
        pagtm.apply(vits14_dinov2_interp, method, r=0.5)
        with torch.no_grad():
            a = upstream.forward_features(x)["x_norm_patchtokens"]
            b = vits14_dinov2_interp.forward_features(x)["x_norm_patchtokens"]
        assert a.shape == b.shape == (2, 265, 384)
        assert (a - b).abs().max() <= 1e-3
    finally:
        pagtm.remove(vits14_dinov2_interp)


def test_upstream_chunked_blocks_and_wrapper(upstream_vits14):
    """torch.hub-style models without chunks, block-chunked ones, and models inside a wrapper."""
    vt = pytest.importorskip("dinov2.models.vision_transformer")
    chunked = vt.vit_small(patch_size=14, img_size=518, init_values=1.0, block_chunks=1).eval()
    sd = {(k.replace("blocks.", "blocks.0.", 1) if k.startswith("blocks.") else k): v for k, v in upstream_vits14.state_dict().items()}
    chunked.load_state_dict(sd)

    class Wrapper(nn.Module):  # like SALAD's backbone wrapper
        def __init__(self, vit):
            super().__init__()
            self.model = vit

    wrapped = Wrapper(chunked)
    pagtm.apply(wrapped, "tome", r=0.5)
    with torch.no_grad():
        f = wrapped.model.forward_features(images(seed=9, size=224))
    assert f["x_norm_patchtokens"].shape == (2, 256 - 10 * 12, 384)
    assert pagtm.last_state(wrapped).tokens_per_layer[-1] == 136
    pagtm.remove(wrapped)
    assert "forward" not in wrapped.model.blocks[0][0].__dict__


def test_registers_are_kept(vits14):
    sd = dict(vits14.state_dict(), register_tokens=torch.randn(1, 4, 384))
    model = pagtm.models.DinoVisionTransformer(pagtm.models.get_config("dinov2_vits14_reg")).eval()
    model.load_state_dict(sd)
    for method in METHODS:
        pagtm.apply(model, method, r=0.5)
        with torch.no_grad():
            f = model.forward_features(images(seed=10, size=224))
        assert f["x_norm_regtokens"].shape == (2, 4, 384)
        assert f["x_norm_patchtokens"].shape == (2, 256 - 10 * 12, 384)
        assert pagtm.last_state(model).num_prefix == 5


def test_remove_restores_exactly(ours):
    x = images(seed=11, size=224)
    with torch.no_grad():
        ref = ours(x)
        pagtm.apply(ours, "pagtm", r=0.5)
        assert not torch.equal(ours(x), ref)
        pagtm.remove(ours)
        assert torch.equal(ours(x), ref)


def test_tome_per_layer_form(ours):
    pagtm.apply(ours, "tome", r=None, tokens_per_layer=[8] * 6 + [0] * 6)
    with torch.no_grad():
        ours.forward_features(images(seed=12, size=224))
    assert pagtm.last_state(ours).tokens_per_layer == [248, 240, 232, 224, 216, 208] + [208] * 6
    assert removals_per_layer(pagtm.MergeConfig(method="tome", tokens_per_layer=5), 256, 12) == [5] * 12


def test_proportional_attention_sdpa_equals_explicit():
    from pagtm.merging.attention import attend
    from pagtm.models.vit import Attention

    torch.manual_seed(0)
    attn = Attention(32, 4).eval()
    x = torch.randn(2, 10, 32)
    bias = torch.rand(2, 10).log1p()
    a, _ = attend(attn, x, bias)
    b, extras = attend(attn, x, bias, return_probs=True)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert torch.allclose(extras.probs.sum(-1), torch.ones(2, 4, 10))
    c, _ = attend(attn, x, None)
    assert not torch.allclose(a, c)  # the bias really changes attention
    _, cls = attend(attn, x, bias, return_cls_probs=True)
    torch.testing.assert_close(cls.cls_probs, extras.probs[:, :, 0])


def test_bad_arguments(ours):
    with pytest.raises(ValueError, match="unknown method 'tomee'; choose one of: tome, tofu, pagtm"):
        pagtm.apply(ours, "tomee", r=0.5)
    for r in (1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match=r"r must be a fraction in \[0, 1\)"):
            pagtm.apply(ours, "pagtm", r=r)
    with pytest.raises(TypeError, match="cannot patch Linear: no DINOv2 ViT found"):
        pagtm.apply(nn.Linear(3, 3), "tome", r=0.5)
    with pytest.raises(TypeError, match="unknown option.*lambda_size"):
        pagtm.apply(ours, "pagtm", r=0.5, lambda_size=0.1)
    pagtm.apply(ours, "pagtm", r=0.95)
    with pytest.raises(ValueError, match=r"block 12 must remove .* tokens but only .* r <= 0\.\d\d works"):
        ours(images(size=224))


def test_importance_path_equals_full_probabilities():
    from pagtm.merging import attention
    from pagtm.models.vit import Attention

    torch.manual_seed(1)
    attn = Attention(64, 4).eval()
    x = torch.randn(5, 30, 64)
    bias = torch.rand(5, 30).log1p()
    full_out, full = attention.attend(attn, x, bias, return_probs=True)
    old = attention.EXPLICIT_CHUNK_BYTES, attention.FUSED_CHUNK_BYTES
    try:  # chunks of 2 images (2 + 2 + 1), fused kernel or not
        attention.EXPLICIT_CHUNK_BYTES = attention.FUSED_CHUNK_BYTES = 2 * 4 * 30 * 30 * 4
        out, extras = attention.attend(attn, x, bias, return_importance=True)
    finally:
        attention.EXPLICIT_CHUNK_BYTES, attention.FUSED_CHUNK_BYTES = old
    torch.testing.assert_close(out, full_out)
    torch.testing.assert_close(extras.importance, full.probs.mean(dim=(1, 2)))
    assert torch.allclose(extras.importance.sum(-1), torch.ones(5))  # each query spreads mass 1


def test_non_square_input_keeps_the_grid(vits14):
    x = torch.randn(1, 3, 224, 322)  # 16 x 23 patches
    pagtm.apply(vits14, "pagtm", r=0.5)
    try:
        with torch.no_grad():
            f = vits14.forward_features(x)
        state = pagtm.last_state(vits14)
    finally:
        pagtm.remove(vits14)
    assert state.grid == (16, 23)
    assert f["x_norm_patchtokens"].shape[1] == 368 - (int(368 * 0.5) // 12) * 12
    assert pagtm.unmerge_to_grid(f["x_norm_patchtokens"], state).shape == (1, 384, 16, 23)


def test_foreign_options_are_refused(ours):
    with pytest.raises(TypeError, match=r"tome does not read option\(s\) importance \(a pagtm option\), lambda_pos"):
        pagtm.apply(ours, "tome", r=0.5, lambda_pos=0.9, use_protection=False, prune_layers=3, importance="cls")
    with pytest.raises(TypeError, match=r"prune_layers \(a tofu option\)"):
        pagtm.apply(ours, "pagtm", r=0.5, prune_layers=2)
    pagtm.apply(ours, "tofu", r=0.5, prune_layers=2, prop_attn=False)  # its own and shared options are fine
    pagtm.remove(ours)


def test_patched_context_restores_even_on_error(ours):
    x = images(seed=8, size=112)
    with torch.no_grad():
        ref = ours(x)
        with pagtm.patched(ours, "pagtm", 0.5) as m:
            assert m(x).shape == ref.shape and pagtm.last_state(m).size.shape[1] == 64 - 12 * 2
        assert "forward" not in ours.blocks[0].__dict__ and torch.equal(ours(x), ref)
        with pytest.raises(ZeroDivisionError):
            with pagtm.patched(ours, "tome", 0.5):
                1 / 0
        assert "forward" not in ours.blocks[0].__dict__


def test_open_readings_as_options(ours):
    """k_max from the tokens entering each block, and I_min/I_max over the merge candidates."""
    import math

    from pagtm.merging.methods.pagtm import attention_penalty

    x = images(seed=9, batch=2, size=322)
    pagtm.apply(ours, "pagtm", r=0.5, k_max_from="layer", record=True)
    with torch.no_grad():
        ours.forward_features(x)
    state = pagtm.last_state(ours)
    pagtm.remove(ours)
    for rec in state.history:
        n = 529 - 22 * (rec["layer"] - 1)
        want = math.floor(0.5 * math.floor(0.2 * n)) if rec["layer"] >= 3 else 0
        got = 0 if rec["protected"] is None else int(rec["protected"][0].sum())
        assert got == want, (rec["layer"], got, want)
    imp = torch.tensor([[0.9, 0.1, 0.2, 0.3, 0.5]])  # token 0 (top importance) is protected
    src, dst = torch.tensor([[1, 3]]), torch.tensor([[2, 4]])
    cand = attention_penalty(imp, src, dst, 0.0, over="candidates")
    every = attention_penalty(imp, src, dst, 0.0, over="all")
    assert cand[0, 0, 0].item() == pytest.approx(1 - (0.15 - 0.1) / (0.5 - 0.1))
    assert every[0, 0, 0].item() == pytest.approx(1 - (0.15 - 0.1) / (0.9 - 0.1))
    with pytest.raises(ValueError, match="importance_range must be"):
        pagtm.MergeConfig(importance_range="some")


def test_a_new_method_is_one_registered_class(ours):
    """The registry is the one place a method lives: a subclass with @register is usable by
    pagtm.apply with its own defaults and options, and nothing else has to change."""
    from pagtm.merging import registry
    from pagtm.merging.base import ReductionMethod

    @registry.register
    class Keep(ReductionMethod):  # ToMe's matching under another name, proportional attention off
        name = "test-keep"
        defaults = {"size_weighted": True, "prop_attn": False}

    try:
        assert "test-keep" in registry.names()
        cfg = pagtm.MergeConfig.from_options("test-keep", 0.5)
        assert cfg.prop_attn is False and cfg.size_weighted is True
        with pytest.raises(TypeError, match=r"test-keep does not read option\(s\) lambda_pos \(a pagtm option\)"):
            pagtm.MergeConfig.from_options("test-keep", 0.5, lambda_pos=0.1)
        with torch.no_grad(), pagtm.patched(ours, "test-keep", 0.5):
            ours.forward_features(images(seed=2, size=112))
            assert pagtm.last_state(ours).tokens_per_layer[-1] == 64 - 24
    finally:
        registry._REGISTRY.pop("test-keep")
