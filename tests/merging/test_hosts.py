"""pagtm.apply on Hugging Face transformers' Dinov2Model / Dinov2WithRegistersModel, with the
embedded ViT-S/14 weights: same outputs unpatched, same merges patched, loud failures."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import pagtm
from pagtm.merging.hosts import PatchError
from tests.conftest import host_cases, images

transformers = pytest.importorskip("transformers", reason="transformers not installed (pip install 'pagtm[hf]')")

SIZE = 322  # 23 x 23 = 529 patch tokens


class HFTokens(nn.Module):
    """Hugging Face model -> the pre-norm tokens, to compare with pagtm's x_prenorm."""

    def __init__(self, hf):
        super().__init__()
        self.hf = hf

    def forward(self, x):
        return self.hf(pixel_values=x, output_hidden_states=True).hidden_states[-1]


@pytest.fixture(scope="module", params=["sdpa", "eager"])
def hf_pair(request, vits14):
    return vits14, pagtm.models.to_hf_model(vits14, attn_implementation=request.param)


@pytest.fixture(scope="module")
def hf_reg_pair(vits14_reg):
    return vits14_reg, pagtm.models.to_hf_model(vits14_reg)


def test_unpatched_outputs_match(hf_pair, hf_reg_pair):
    x = images(0, 2, SIZE)
    for ours, hf in (hf_pair, hf_reg_pair):
        with torch.no_grad():
            a = ours.forward_features(x)
            b = hf(pixel_values=x).last_hidden_state
        torch.testing.assert_close(b[:, 0], a["x_norm_clstoken"], atol=1e-4, rtol=0)
        torch.testing.assert_close(b[:, ours.num_prefix_tokens:], a["x_norm_patchtokens"], atol=1e-4, rtol=0)


@pytest.mark.parametrize("which", ["plain", "registers"])
def test_patched_merges_exactly_like_pagtms_vit(which, hf_pair, hf_reg_pair):
    ours, hf = hf_pair if which == "plain" else hf_reg_pair
    cases = host_cases(ours, HFTokens(hf), lambda: images(1, 2, SIZE))
    for method, st_ours, st_hf, a, b in cases:
        assert st_hf.tokens_per_layer == [529 - 22 * (l + 1) for l in range(12)], method
        assert st_hf.num_prefix == ours.num_prefix_tokens
        assert torch.equal(st_hf.assign, st_ours.assign), method  # the same tokens merged, every image
        torch.testing.assert_close(st_hf.size, st_ours.size)
        torch.testing.assert_close(b, a, atol=1e-4, rtol=0)
        assert b.shape[1] == ours.num_prefix_tokens + 529 - 22 * 12


def test_a_stage_schedule_merges_alike_in_the_hf_host(hf_pair):
    """The stage schedule through Hugging Face's Dinov2Model: the same three merge steps, tokens and
    sizes as pagtm's ViT."""
    ours, hf = hf_pair
    cases = host_cases(ours, HFTokens(hf), lambda: images(1, 2, SIZE), methods=["tome", "pagtm"], schedule="stages")
    for method, st_ours, st_hf, a, b in cases:
        assert st_hf.tokens_per_layer == [529] * 3 + [433] * 3 + [337] * 3 + [241] * 3, method
        assert torch.equal(st_hf.assign, st_ours.assign), method
        torch.testing.assert_close(st_hf.size, st_ours.size)
        torch.testing.assert_close(b, a, atol=1e-4, rtol=0)


def test_r0_is_bit_identical_and_remove_restores(hf_pair):
    _, hf = hf_pair
    x = images(2, 2, SIZE)
    with torch.no_grad():
        ref = hf(pixel_values=x).last_hidden_state
        for method in pagtm.merging.METHODS:
            pagtm.apply(hf, method, r=0.0)
            assert torch.equal(hf(pixel_values=x).last_hidden_state, ref), method
        pagtm.apply(hf, "pagtm", r=0.5)
        assert hf(pixel_values=x).last_hidden_state.shape[1] < ref.shape[1]
        pagtm.remove(hf)
        assert torch.equal(hf(pixel_values=x).last_hidden_state, ref)
    assert not any("forward" in m.__dict__ or "_pagtm_ctx" in m.__dict__ for m in hf.modules())
    assert not hf.embeddings.patch_embeddings._forward_pre_hooks and not hf._forward_pre_hooks


def test_inside_a_wrapper_and_classification_head(vits14):
    cfg = pagtm.models.convert.hf_config(vits14)
    clf = transformers.Dinov2ForImageClassification(cfg.__class__(**{**cfg.to_dict(), "num_labels": 3})).eval()
    hf = pagtm.models.to_hf_model(vits14)
    clf.dinov2.load_state_dict(hf.state_dict())
    with torch.no_grad(), pagtm.patched(clf, "tome", 0.5):
        clf(pixel_values=images(3, 1, SIZE))
        assert pagtm.last_state(clf).tokens_per_layer[-1] == 529 - 22 * 12


def test_foreign_options_refused(hf_pair):
    _, hf = hf_pair
    with pytest.raises(TypeError, match="tome does not read option"):
        pagtm.apply(hf, "tome", r=0.5, lambda_pos=0.9)
    assert not any("forward" in m.__dict__ for m in hf.modules())


def test_patches_that_cannot_apply_fail_loudly(vits14):
    hf = pagtm.models.to_hf_model(vits14)
    x = images(4, 1, SIZE)
    hf.config._attn_implementation = "flash_attention_2"
    with pytest.raises(PatchError, match="attn_implementation='sdpa' or 'eager'"):
        pagtm.apply(hf, "pagtm", 0.5)
    hf.config._attn_implementation = "sdpa"
    pagtm.apply(hf, "pagtm", 0.5)
    with pytest.raises(PatchError, match="output_attentions=True is not available"), torch.no_grad():
        hf(pixel_values=x, output_attentions=True)
    with pytest.raises(PatchError, match="mask"), torch.no_grad():
        hf.encoder.layer[0](torch.zeros(1, 530, 384), torch.zeros(1, 1, 530, 530))
    pagtm.remove(hf)
    compiled = torch.compile(hf)
    with pytest.raises(PatchError, match="Patch first, then compile"):
        pagtm.apply(compiled, "tome", 0.5)

    class OddAttention(nn.Module):
        def forward(self, x, *a, **k):
            return x, None

    hf.encoder.layer[3].attention = OddAttention()
    with pytest.raises(PatchError, match="layer 3 has an attention module pagtm does not know"):
        pagtm.apply(hf, "tome", 0.5)


def test_converters_round_trip(vits14, vits14_reg):
    for model in (vits14, vits14_reg):
        sd = model.state_dict()
        for layout in (4, 5):
            back = pagtm.models.from_hf(pagtm.models.to_hf(sd, layout))
            assert back.keys() == sd.keys() and all(torch.equal(back[k], sd[k]) for k in sd), layout


def test_load_reads_hf_checkpoints(vits14, tmp_path):
    from safetensors.torch import save_file

    hf = pagtm.models.to_hf_model(vits14)
    path = tmp_path / "model.safetensors"
    save_file({f"dinov2.{k}": v.contiguous() for k, v in hf.state_dict().items()}, str(path))
    loaded = pagtm.models.load("dinov2_vits14", weights=path)
    assert loaded.cfg.interpolation == "hf"
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), vits14.state_dict().values()))
