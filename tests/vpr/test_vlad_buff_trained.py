"""VLAD-BuFF's trained head: the official checkpoint layout, a loop reference from the paper's
equations, and what merged tokens must leave unchanged."""

from __future__ import annotations

import math

import pytest
import torch

import pagtm
from pagtm.vpr.aggregators import VLADBuFF
from pagtm.vpr.tokens import TokenSet, encode_tokens
from tests.conftest import images

# Ahmedest61/VLAD-BuFF, DINOv2 ViT-B/14 at 322 px: the head of dnv2_NV_192PCA_AB_wpca4096_last.ckpt as
# add_pca.py saves it (name -> shape; the 8192 model has no pca_* and WPCA_8192 [8192, 64 * 768, 1, 1]).
OFFICIAL_192PCA = {
    "aggregator.pca_mean": (768,),
    "aggregator.pca_rot": (192, 768),
    "aggregator.conv.weight": (64, 192, 1, 1),
    "aggregator.centroids": (64, 192),
    "aggregator.ab_params": (3,),
    "WPCA_4096.0.weight": (4096, 64 * 192, 1, 1),
    "WPCA_4096.0.bias": (4096,),
}


def _tokens(patches, size=None):
    B, n, C = patches.shape
    idx = torch.arange(n).expand(B, n)
    return TokenSet(cls=torch.zeros(B, C), patches=patches, prenorm=patches,
                    size=torch.ones(B, n) if size is None else size, pos=idx, assign=idx, grid=(1, n))


def _random_head(g, **kw) -> VLADBuFF:
    head = VLADBuFF(**kw).eval()
    with torch.no_grad():
        for name, p in head.named_parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (0.3 if "ab_" not in name else 1.0))
        if head.aggregator.antiburst:
            head.aggregator.ab_params.copy_(torch.tensor([8.0, 7.0, 0.9]) + 0.1 * torch.randn(3, generator=g))
        if head.aggregator.per_cluster:
            head.aggregator.ab_cc.copy_(torch.tensor([8.0, 7.0, 1.0]) + torch.randn(head.aggregator.clusters, 3,
                                                                                      generator=g))
    return head


def _loop_reference(head: VLADBuFF, patches: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """The paper's equations one image, one token, one cluster at a time (float64)."""
    agg = head.aggregator
    sd = {k: v.double() for k, v in head.state_dict().items()}
    out = []
    for b in range(patches.shape[0]):
        xs, s = [], [float(v) for v in size[b]]
        for x in patches[b].double():
            x = x / x.norm()
            if agg.pre_pca is not None:
                x = sd["aggregator.pca_rot"] @ (x - sd["aggregator.pca_mean"])
                x = x / x.norm()
            xs.append(x)
        W, C = sd["aggregator.conv.weight"][:, :, 0, 0], sd["aggregator.centroids"]
        K, n = W.shape[0], len(xs)
        a = []
        for x in xs:
            e = [math.exp(float(W[k] @ x)) for k in range(K)]
            a.append([v / sum(e) for v in e])
        if agg.antiburst:
            for i in range(n):
                if agg.per_cluster:
                    w, bb, p = (sum(a[i][k] * float(sd["aggregator.ab_cc"][k, c]) for k in range(K)) for c in range(3))
                else:
                    w, bb, p = (float(v) for v in sd["aggregator.ab_params"])
                count = sum(s[j] / (1 + math.exp(-(w * (2 * float(xs[i] @ xs[j]) - 2) + bb))) for j in range(n))
                a[i] = [v / count**p for v in a[i]]
        V = [sum(s[i] * a[i][k] * (xs[i] - C[k]) for i in range(n)) for k in range(K)]
        v = torch.cat([vk / vk.norm() for vk in V])
        v = v / v.norm()
        if head.post_pca is not None:
            v = sd["WPCA.0.weight"][:, :, 0, 0] @ v + sd["WPCA.0.bias"]
            v = v / v.norm()
        out.append(v)
    return torch.stack(out).float()


@pytest.mark.parametrize("kw", [
    dict(dim=16, clusters=4, pre_pca=None, post_pca=10),
    dict(dim=16, clusters=4, pre_pca=8, post_pca=6),
    dict(dim=16, clusters=4, pre_pca=8, post_pca=None, per_cluster=True),
    dict(dim=16, clusters=4, pre_pca=None, post_pca=None, antiburst=False),
])
def test_forward_matches_the_papers_equations_on_random_tokens(kw):
    g = torch.Generator().manual_seed(0)
    head = _random_head(g, **kw)
    patches = torch.randn(2, 30, 16, generator=g)
    patches[:, 5:9] = patches[:, 4:5] + 0.05 * torch.randn(2, 4, 16, generator=g)  # a burst
    size = torch.randint(1, 4, (2, 30), generator=g).float()
    with torch.no_grad():
        got = head(_tokens(patches, size))
    torch.testing.assert_close(got, _loop_reference(head, patches, size), rtol=1e-4, atol=1e-5)


def test_forward_matches_the_papers_equations_on_real_vit_tokens(vits14):
    g = torch.Generator().manual_seed(1)
    head = _random_head(g, dim=384, clusters=6, pre_pca=24, post_pca=12)
    with torch.no_grad(), pagtm.patched(vits14, "tome", 0.5):
        tokens = encode_tokens(vits14, images(0, 1, 224))
        got = head(tokens)
    assert (tokens.size > 1).any()
    torch.testing.assert_close(got, _loop_reference(head, tokens.patches, tokens.size), rtol=1e-4, atol=1e-5)


def test_the_anti_burst_weighting_is_not_trivial():
    g = torch.Generator().manual_seed(2)
    head = _random_head(g, dim=16, clusters=4, post_pca=None)
    patches = torch.randn(1, 20, 16, generator=g)
    patches[:, 10:] = patches[:, :1]  # half the tokens repeat one
    with torch.no_grad():
        a = head(_tokens(patches))
        head.aggregator.antiburst = False
        b = head(_tokens(patches))
    assert (a - b).abs().max() > 1e-2


def test_official_layout_loads_strictly_with_the_backbone(vits14, tmp_path):
    """The 192-D pre-pool PCA model's head at its official names and shapes, next to a backbone under
    backbone.model. (ViT-S here for size; the released one is ViT-B), as a Lightning file."""
    g = torch.Generator().manual_seed(3)
    head = {k: torch.randn(s, generator=g) * 0.02 for k, s in OFFICIAL_192PCA.items()}
    backbone = {f"backbone.model.{k}": v for k, v in vits14.state_dict().items()}
    path = tmp_path / "dnv2_NV_192PCA_AB_wpca4096_last.ckpt"
    torch.save({"num_pcs": 4096, "state_dict": {**backbone, **head}}, path)
    model = VLADBuFF.from_checkpoint(path)
    assert (model.aggregator.pre_pca, model.post_pca, model.aggregator.clusters) == (192, 4096, 64)
    sd = model.state_dict()
    for k, v in head.items():
        assert torch.equal(sd[k.replace("WPCA_4096.", "WPCA.")], v)
    assert set(sd) == {k.replace("WPCA_4096.", "WPCA.") for k in head}
    backbone_model = pagtm.models.load("dinov2_vits14", weights=path, interpolation="hf")
    assert all(torch.equal(a, b) for a, b in zip(backbone_model.state_dict().values(), vits14.state_dict().values()))
    # the configuration is the published one, and the 8192 model's keys and shapes too
    assert {k: tuple(v.shape) for k, v in VLADBuFF.published("dnv2_NV_192PCA_AB_wpca4096").state_dict().items()} == {
        k.replace("WPCA_4096.", "WPCA."): s for k, s in OFFICIAL_192PCA.items()}
    big = {k: tuple(v.shape) for k, v in VLADBuFF.published("dnv2_NV_AB_wpca8192").state_dict().items()}
    assert big == {"aggregator.conv.weight": (64, 768, 1, 1), "aggregator.centroids": (64, 768),
                   "aggregator.ab_params": (3,), "WPCA.0.weight": (8192, 64 * 768, 1, 1), "WPCA.0.bias": (8192,)}


@pytest.mark.parametrize("change,message", [
    (lambda sd: sd.update({"aggregator.ab_t": torch.ones(1)}), "unexpected key aggregator.ab_t"),
    (lambda sd: sd.update({"aggregator.centroids": torch.zeros(64, 100)}), "aggregator.centroids has shape"),
    (lambda sd: sd.pop("aggregator.centroids"), "no VLAD-BuFF head"),
    (lambda sd: sd.pop("WPCA_4096.0.bias"), "lacks WPCA.0.bias"),
])
def test_wrong_keys_or_shapes_are_refused_by_name(tmp_path, change, message):
    sd = {k: torch.zeros(s) for k, s in OFFICIAL_192PCA.items() if not k.startswith("WPCA")}
    sd["WPCA_4096.0.weight"], sd["WPCA_4096.0.bias"] = torch.zeros(8, 64 * 192, 1, 1), torch.zeros(8)
    change(sd)
    path = tmp_path / "head.ckpt"
    torch.save({"state_dict": sd}, path)
    with pytest.raises(pagtm.models.CheckpointError, match=message):
        VLADBuFF.from_checkpoint(path)


def test_merged_tokens_r0_and_identical_merges_leave_the_descriptor(vits14):
    g = torch.Generator().manual_seed(4)
    head = _random_head(g, dim=384, clusters=6, pre_pca=24, post_pca=12)
    img = images(0, 2, 224)
    with torch.no_grad():
        plain = head(encode_tokens(vits14, img))
        with pagtm.patched(vits14, "tome", 0.0):
            r0 = head(encode_tokens(vits14, img))
    assert torch.equal(plain, r0)
    # token t repeated 1, 2 or 3 times: one token of that size per group describes the same set
    x = torch.randn(1, 10, 384, generator=g)
    counts = torch.tensor([1, 2, 3, 1, 2, 3, 1, 2, 3, 3])
    with torch.no_grad():
        dup = head(_tokens(x.repeat_interleave(counts, dim=1)))
        merged = head(_tokens(x, counts.float()[None]))
        torch.testing.assert_close(merged, dup, rtol=1e-5, atol=1e-6)
        unweighted = VLADBuFF(dim=384, clusters=6, pre_pca=24, post_pca=12, size_weighted=False)
        unweighted.load_state_dict(head.state_dict())
        assert (unweighted(_tokens(x, counts.float()[None])) - dup).abs().max() > 1e-3


def test_cli_evaluates_a_checkpoint_with_the_trained_head(vits14, gardens, tmp_path, monkeypatch):
    """From the command line as a user would: --agg vlad-buff-trained takes its head, and the backbone,
    from --weights; without --weights it says what it needs before any work."""
    import json

    from click.testing import CliRunner

    from pagtm.cli import main

    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    g = torch.Generator().manual_seed(5)
    head = _random_head(g, dim=384, clusters=8, pre_pca=32, post_pca=16)
    sd = {f"backbone.model.{k}": v for k, v in vits14.state_dict().items()}
    sd.update({k.replace("WPCA.", "WPCA_16."): v for k, v in head.state_dict().items()})
    path = tmp_path / "vladbuff_vits.ckpt"
    torch.save({"state_dict": sd, "num_pcs": 16}, path)
    out = tmp_path / "out"
    args = ["table", "--data", str(gardens), "--limit", "6", "--size", "112", "--r", "0.5", "--methods", "none,tome",
            "--agg", "cls,vlad-buff-trained", "--out", str(out)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2 and "--agg vlad-buff-trained is a trained head: pass its checkpoint with --weights" in res.output
    res = CliRunner().invoke(main, args + ["--weights", str(path)])
    assert res.exit_code == 0, res.output
    rows = json.loads((out / "table.json").read_text())["rows"]
    assert [r["method"] for r in rows] == ["none", "tome"] and all("vlad-buff-trained_R@1" in r for r in rows)


def test_index_and_localize_with_the_trained_head(vits14, gardens, tmp_path, monkeypatch):
    import shutil

    from click.testing import CliRunner

    from pagtm.cli import main

    monkeypatch.setenv("PAGTM_CACHE", str(tmp_path / "cache"))
    db = tmp_path / "db"
    db.mkdir()
    for f in sorted((gardens / "day_left").glob("*.jpg"))[:3]:
        shutil.copy(f, db / f.name)
    g = torch.Generator().manual_seed(6)
    head = _random_head(g, dim=384, clusters=8, pre_pca=None, post_pca=12)
    sd = {f"backbone.model.{k}": v for k, v in vits14.state_dict().items()}
    sd.update({k.replace("WPCA.", "WPCA_12."): v for k, v in head.state_dict().items()})
    ckpt = tmp_path / "vb.ckpt"
    torch.save({"state_dict": sd}, ckpt)
    res = CliRunner().invoke(main, ["index", str(db), "--out", str(tmp_path / "idx"), "--agg", "vlad-buff-trained",
                                    "--weights", str(ckpt), "--size", "112"])
    assert res.exit_code == 0, res.output
    assert "3 descriptors of dimension 12" in res.output, res.output
    first = sorted(db.iterdir())[0]
    res = CliRunner().invoke(main, ["localize", str(tmp_path / "idx"), str(first), "--weights", str(ckpt),
                                    "--top-k", "1", "--out", str(tmp_path / "m.csv")])
    assert res.exit_code == 0, res.output
    assert first.name in (tmp_path / "m.csv").read_text().splitlines()[1]  # an indexed image finds itself
