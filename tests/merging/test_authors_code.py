"""ToMe, ToFu and PiToMe block by block against references written from their authors' code.

The references below follow what facebookresearch/ToMe (``tome/merge.py``: bipartite_soft_matching,
merge_wavg; ``tome/patch/timm.py``: proportional attention) and hchautran/PiToMe at 550b5dee
(``algo/pitome/merge.py``: pitome_vision, pitome, pitome_bsm; ``algo/pitome/patch/deit.py``: the
first ceil(L/2) blocks take pitome_bsm, margins 0.75 - 0.75 l / L, no proportional attention) do,
in their layout: the whole sequence with CLS first, one image at a time, the token order their
concatenations leave. They are written here from those semantics (no code of theirs is used) and
run the embedded ViT-S/14's own weights, so pagtm's forwards must merge the same groups in every
block and end at the same CLS token.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

import pagtm
from tests.conftest import GARDENS

SIZE, R = 322, 22  # 529 patch tokens, 22 merged per block: the r = 0.5 schedule


def _noise() -> torch.Tensor:
    return torch.randn(2, 3, SIZE, SIZE, generator=torch.Generator().manual_seed(0))


def _photos() -> torch.Tensor:
    files = sorted((GARDENS / "day_left").glob("*")) if (GARDENS / "day_left").is_dir() else []
    if not files:
        pytest.skip(f"no GardensPoint images under {GARDENS} (set PAGTM_DATA)")
    return torch.stack([pagtm.models.preprocess(f, size=SIZE) for f in (files[3], files[120])])


# ToMe and ToFu keep the code's token order, so pagtm and the reference run the same sums in the
# same order and merge the same groups end to end. PiToMe's code leaves its tokens in energy order
# while pagtm keeps the original one: the attention then sums its keys in another order, the
# energies differ by rounding (~1e-7), and 529 energies in a block have neighbours closer than
# that, so which of two near-equal tokens becomes a source differs between CPUs. PiToMe is
# therefore compared block by block on pagtm's own keys (test_pitome_decides_as_the_authors_code).
CASES = [("tome", _noise), ("tofu", _noise), ("tome", _photos), ("tofu", _photos)]


def _attention(blk, x: torch.Tensor, size: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """One image's attention, explicit softmax; size: [T] adds log(size) to every key (ToMe's
    proportional attention). x: [T, C] -> (output [T, C], head-averaged keys [T, D])."""
    T, C = x.shape
    H = blk.attn.num_heads
    q, k, v = blk.attn.qkv(blk.norm1(x)).reshape(T, 3, H, C // H).permute(1, 2, 0, 3)
    logits = q @ k.transpose(-1, -2) / math.sqrt(C // H)
    if size is not None:
        logits = logits + size.log()[None, None, :]
    out = (logits.softmax(-1) @ v).transpose(0, 1).reshape(T, C)
    return blk.attn.proj(out), k.mean(0)


def _wavg(x, size, groups, keep_a, a, b, src, dst, mode="mean"):
    """Sources a[src] into destinations b[dst], layout [CLS?] + a[keep_a] + b (as the codes' cat).
    mode "mean": size-weighted mean; "prune": sources dropped (ToFu's early blocks, their size
    still booked to the destination); "mlerp": ToFu's norm-preserving mean."""
    xs = x * size[:, None]
    bx, bs = xs[b].clone(), size[b].clone()
    bmax = x[b].norm(dim=-1).clone()
    bgroups = [set(groups[i]) for i in b]
    for s_pos, d_pos in zip(src.tolist(), dst.tolist()):
        bx[d_pos] += xs[a[s_pos]]
        bs[d_pos] += size[a[s_pos]]
        bmax[d_pos] = torch.maximum(bmax[d_pos], x[a[s_pos]].norm())
        bgroups[d_pos] |= groups[a[s_pos]]
    merged = bx / bs[:, None]
    if mode == "prune":
        merged = x[b]
    elif mode == "mlerp":
        merged = merged / merged.norm(dim=-1, keepdim=True) * bmax[:, None]
    order = [a[i] for i in keep_a]
    return (torch.cat([x[order], merged]), torch.cat([size[order], bs]),
            [groups[i] for i in order] + bgroups)


def _tome_block(blk, x, size, groups, r, mode):
    """bipartite_soft_matching with class_token=True on the whole sequence, then merge_wavg."""
    out, metric = _attention(blk, x, size)
    x = x + blk.ls1(out)
    T = x.shape[0]
    a, b = list(range(0, T, 2)), list(range(1, T, 2))
    metric = metric / metric.norm(dim=-1, keepdim=True)
    scores = metric[a] @ metric[b].T
    scores[0, :] = -math.inf  # CLS (index 0 of the sources) never merges
    node_max, node_idx = scores.max(dim=-1)
    edge = node_max.argsort(descending=True)
    src, unm = edge[:r], edge[r:].sort().values  # ToMe sorts the unmerged sources with a class token
    x, size, groups = _wavg(x, size, groups, unm.tolist(), a, b, src, node_idx[src], mode)
    return x + blk.ls2(blk.mlp(blk.norm2(x))), size, groups


def _pitome_decision(metric: torch.Tensor, r: int, margin: float, bsm: bool):
    """pitome_vision's choice on the patch keys [n, D]: (a, b, src, dst, keep), sources a[src[j]]
    merging into destinations b[dst[j]], the unmerged a[keep] in front of b in the code's layout.
    bsm: all tokens alternately in energy order, ToMe's best edges (pitome_bsm); else the 2r most
    energetic, every source merging, the rest protected (pitome)."""
    m = F.normalize(metric, dim=-1)
    sim = m @ m.T
    energy = F.elu(sim - margin).mean(dim=-1)
    idx = energy.argsort(descending=True).tolist()
    if bsm:
        a, b = idx[0::2], idx[1::2]
        node_max, node_idx = sim[a][:, b].max(dim=-1)
        edge = node_max.argsort(descending=True)
        src, keep = edge[:r], edge[r:].tolist()  # unmerged sources in edge order
        return a, b, src, node_idx[src], keep
    a, b = idx[: 2 * r][0::2], idx[: 2 * r][1::2]
    src, dst = torch.arange(r), sim[a][:, b].argmax(dim=-1)
    protected = idx[2 * r:]
    return protected + a, b, src + len(protected), dst, list(range(len(protected)))  # layout: [protected, dst]


def _pitome_block(blk, x, size, groups, r, margin, bsm):
    """pitome_vision on the patch tokens (CLS kept in front): pitome_bsm or pitome, merge_wavg."""
    out, metric = _attention(blk, x, None)  # the code's block never passes sizes to its attention
    x = x + blk.ls1(out)
    cls, x, size, groups = x[:1], x[1:], size[1:], groups[1:]
    a, b, src, dst, keep = _pitome_decision(metric[1:], r, margin, bsm)
    x, size, groups = _wavg(x, size, groups, keep, a, b, src, dst)
    x = torch.cat([cls, x])
    size, groups = torch.cat([torch.ones(1), size]), [set()] + groups
    return x + blk.ls2(blk.mlp(blk.norm2(x))), size, groups


def _pitome_schedule(layer: int, depth: int) -> tuple[float, bool]:
    """The code's ViT patch: margin 0.75 - 0.75 l / L, pitome_bsm in the first ceil(L / 2) blocks."""
    return 0.75 - 0.75 * layer / depth, layer < math.ceil(depth * 0.5)


def _reference(vit, image, method):
    """CLS token [C] and, per block, the groups of original patches of the tokens (in order)."""
    x = vit.prepare_tokens(image[None])[0]
    n = x.shape[0] - 1
    size = torch.ones(n + 1)
    groups = [set()] + [{p} for p in range(n)]
    L = len(vit.blocks)
    per_block = []
    for layer, blk in enumerate(vit.blocks):
        if method == "pitome":
            x, size, groups = _pitome_block(blk, x, size, groups, R, *_pitome_schedule(layer, L))
        else:
            mode = "mean" if method == "tome" else ("prune" if layer < L // 2 else "mlerp")
            x, size, groups = _tome_block(blk, x, size, groups, R, mode)
        per_block.append([frozenset(g) for g in groups[1:]])
    return vit.norm(x)[0], per_block


def _pagtm_groups(assign: torch.Tensor) -> list[frozenset]:
    """assign [N] (token of every original patch) -> groups of patches, in token order."""
    groups: dict[int, set] = {}
    for p, t in enumerate(assign.tolist()):
        groups.setdefault(t, set()).add(p)
    return [frozenset(groups[t]) for t in range(len(groups))]


@pytest.mark.parametrize("method,make", CASES, ids=[f"{m}-{f.__name__[1:]}" for m, f in CASES])
def test_merges_the_groups_of_the_authors_code_in_every_block(vits14, method, make):
    images = make()
    with torch.no_grad(), pagtm.patched(vits14, method, tokens_per_layer=R, record=True):
        cls = vits14(images)
        state = pagtm.last_state(vits14)
        steps = [h["assign"] for h in state.history[1:]] + [state.assign]
    for b in range(images.shape[0]):
        with torch.no_grad():
            ref_cls, ref_blocks = _reference(vits14, images[b], method)
        for layer, (ref, assign) in enumerate(zip(ref_blocks, steps), start=1):
            # the same groups in the same order: ToMe's order decides every later split
            assert _pagtm_groups(assign[b]) == ref, f"image {b}, block {layer}: other groups or order than the code's"
        assert (cls[b] - ref_cls).abs().max() < 1e-4


@pytest.mark.parametrize("make", [_noise, _photos], ids=["noise", "photos"])
def test_pitome_decides_as_the_authors_code_in_every_block(vits14, make):
    """In every block, the code's choice (margin, pitome_bsm or pitome, energies, split, edges) made
    on the keys pagtm's block computed, applied to pagtm's groups entering the block, gives the
    groups pagtm's block leaves, for every image of the batch."""
    images = make()
    seen = []  # per block: (layer, patch keys [B, n, D], assign [B, N] before the step)
    with torch.no_grad(), pagtm.patched(vits14, "pitome", tokens_per_layer=R):
        step = pagtm.context(vits14).method
        reduce = step.reduce

        def spy(x, extras, state, layer, m, k):
            seen.append((layer, extras.keys[:, state.num_prefix:].clone(), state.assign.clone()))
            return reduce(x, extras, state, layer, m, k)

        step.reduce = spy
        vits14(images)
        final = pagtm.last_state(vits14).assign
    depth = len(vits14.blocks)
    assert [layer for layer, _, _ in seen] == list(range(depth))
    after = [assign for _, _, assign in seen[1:]] + [final]
    for (layer, keys, before), assign in zip(seen, after):
        for b in range(images.shape[0]):
            groups = _pagtm_groups(before[b])
            a, d, src, dst, keep = _pitome_decision(keys[b], R, *_pitome_schedule(layer, depth))
            n = len(groups)  # the reference's merge books the groups; its tokens are not compared here
            _, _, merged = _wavg(torch.zeros(n, 1), torch.ones(n), groups, keep, a, d, src, dst)
            expected = {frozenset(g) for g in merged}
            assert set(_pagtm_groups(assign[b])) == expected, f"image {b}, block {layer + 1}: other groups than the code's"


@pytest.mark.parametrize("method", ["tome", "pitome"])
def test_the_previous_readings_merge_other_groups(vits14, method):
    """The old defaults (original order; the paper's energy, top-2m everywhere) are kept as
    options and really differ from the code's semantics after the first blocks."""
    images = _noise()
    old = {"tome": {"token_order": "original"}, "pitome": {"energy": "paper", "bsm_fraction": 0.0}}[method]
    with torch.no_grad():
        with pagtm.patched(vits14, method, tokens_per_layer=R, record=True):
            vits14(images[:1])
            new = pagtm.last_state(vits14).assign.clone()
        with pagtm.patched(vits14, method, tokens_per_layer=R, record=True, **old):
            vits14(images[:1])
            before = pagtm.last_state(vits14).assign.clone()
    assert set(_pagtm_groups(new[0])) != set(_pagtm_groups(before[0]))


@pytest.mark.parametrize("method", ["tome", "tofu", "pagtm", "pitome", "topk"])
@pytest.mark.parametrize("order", ["original", "tome"])
def test_token_state_follows_the_tokens_in_either_order(vits14, method, order):
    """Sizes, positions and the source map describe the tokens as they stand, in both orders:
    a token's size is its group's, it sits on one of its own patches, and unmerge_to_grid puts
    every token back on exactly its patches."""
    from pagtm.merging.state import unmerge_to_grid

    images = _noise()[:, :, :224, :224]
    with torch.no_grad(), pagtm.patched(vits14, method, r=0.5, token_order=order):
        patches = vits14.forward_features(images)["x_norm_patchtokens"]
        state = pagtm.last_state(vits14)
    grid = unmerge_to_grid(patches, state)  # [B, C, h, w]
    for b in range(images.shape[0]):
        groups = _pagtm_groups(state.assign[b])
        assert len(groups) == patches.shape[1]
        assert state.size[b].tolist() == [float(len(g)) for g in groups]
        assert all(int(p) in g for p, g in zip(state.pos[b], groups))
        flat = grid[b].flatten(1)  # [C, N]
        for t, g in enumerate(groups):
            for p in g:
                assert torch.equal(flat[:, p], patches[b, t])


@pytest.mark.parametrize("method", ["tome", "pagtm"])
def test_the_order_changes_nothing_within_one_merging_block(vits14, method):
    """Attention and MLP do not depend on the token order, so with a single merging block both
    orders end at the same CLS and the same groups; only later splits see the order."""
    images = _noise()[:1, :, :224, :224]
    out = {}
    for order in ("original", "tome"):
        with torch.no_grad(), pagtm.patched(vits14, method, tokens_per_layer=[40] + [0] * 11, token_order=order):
            cls = vits14(images)
            out[order] = cls, set(_pagtm_groups(pagtm.last_state(vits14).assign[0]))
    assert out["original"][1] == out["tome"][1]
    torch.testing.assert_close(out["original"][0], out["tome"][0], rtol=1e-4, atol=1e-4)


def test_ablate_readings_set_the_previous_readings_beside_the_default():
    from pagtm.vpr.evaluate import ablation_configs

    rows = ablation_configs("pitome", readings=True)
    assert rows[0] == ("pitome", "pitome", {})
    paper = dict(energy="paper", bsm_fraction=0.0, margin=0.9, prop_attn=True)  # pagtm 0.12's PiToMe
    assert ("pitome", "pitome paper (energy, top-2m, margin 0.9, prop. attention)", paper) in rows
    assert ablation_configs("tome", readings=True) == [("tome", "tome", {}),
                                                       ("tome", "tome original order", {"token_order": "original"})]
    with pytest.raises(ValueError, match="pitome declares no ablation; methods with one: pagtm; with --readings also"):
        ablation_configs("pitome", readings=False)
