"""Each method's reduction step against a slow, obviously-correct loop written here."""

import itertools
import math

import pytest
import torch

from pagtm.merging import MergeConfig
from pagtm.merging.registry import method_class
from pagtm.merging.state import TokenState
from pagtm.merging.attention import AttentionExtras

P = 1  # CLS only


def _case(seed, n_side=6, C=8, heads=2, merged_layers=0):
    g = torch.Generator().manual_seed(seed)
    B, n = 2, n_side * n_side
    x = torch.randn(B, P + n, C, generator=g)
    keys = torch.randn(B, P + n, 4, generator=g)
    probs = torch.randn(B, heads, P + n, P + n, generator=g).softmax(-1)
    state = TokenState.start(B, (n_side, n_side), P, "cpu", torch.float32)
    if merged_layers:  # tokens of unequal sizes at scattered positions
        state.size = torch.randint(1, 4, (B, n), generator=g).float()
        state.pos = torch.stack([torch.randperm(n, generator=g) for _ in range(B)])
    # what attention(return_importance=True) returns; the loop below reads the full probabilities
    return x, AttentionExtras(keys=keys, probs=probs, importance=probs.mean(dim=(1, 2)), cls_probs=probs[:, :, 0]), state


def _reference(cfg, layer, m, k, x, extras, state, depth):
    """Loops over images, tokens and pairs; follows the papers' text directly."""
    outs = []
    for b in range(x.shape[0]):
        toks = [x[b, P + i] for i in range(x.shape[1] - P)]
        n = len(toks)
        keys = [extras.keys[b, P + i] for i in range(n)]
        imp = [float(extras.probs[b, :, :, P + i].mean()) for i in range(n)]
        size = [float(state.size[b, i]) for i in range(n)]
        w = state.grid[1]
        rc = [(int(state.pos[b, i]) // w, int(state.pos[b, i]) % w) for i in range(n)]
        attn_on = cfg.method == "pagtm" and layer + 1 >= cfg.attention_from_layer
        protected = set()
        if attn_on and cfg.use_protection:
            protected = set(sorted(range(n), key=lambda i: -imp[i])[:k])
        cand = [i for i in range(n) if i not in protected]
        dst, src = cand[0::2], cand[1::2]

        def cos(i, j):
            return float(keys[i] @ keys[j] / (keys[i].norm() * keys[j].norm()))

        d = {(a, c): math.dist(rc[a], rc[c]) for a in src for c in dst}
        dmin, dmax = min(d.values()), max(d.values())
        imin, imax = min(imp), max(imp)

        def score(i, j):
            if cfg.method != "pagtm":
                return cos(i, j)
            s = cfg.lambda_feat * cos(i, j) if cfg.use_feat else 0.0
            if cfg.use_pos:
                s += cfg.lambda_pos * (1 - (d[i, j] - dmin) / (dmax - dmin + cfg.eps))
            if attn_on and cfg.use_att_penalty:
                s += cfg.lambda_att * (1 - ((imp[i] + imp[j]) / 2 - imin) / (imax - imin + cfg.eps))
            return s

        best = {i: max(dst, key=lambda j: score(i, j)) for i in src}
        chosen = sorted(src, key=lambda i: -score(i, best[i]))[:m]
        groups = {j: [j] for j in dst}
        for i in chosen:
            groups[best[i]].append(i)
        new = list(toks)
        for j, members in groups.items():
            if len(members) == 1:
                continue
            wts = [size[i] if cfg.size_weighted else 1.0 for i in members]
            mean = sum(wt * toks[i] for wt, i in zip(wts, members)) / sum(wts)
            if cfg.method == "tofu":
                prune = layer < (depth // 2 if cfg.prune_layers is None else cfg.prune_layers)
                if prune:
                    mean = toks[j]
                else:
                    mean = mean / mean.norm() * max(toks[i].norm() for i in members)
            new[j] = mean
        if cfg.token_order == "tome":  # ToMe's cat([unmerged sources, destinations])
            kept = [new[i] for i in range(n) if i not in chosen and i not in groups] + [new[j] for j in dst]
        else:
            kept = [new[i] for i in range(n) if i not in chosen]
        outs.append(torch.cat([x[b, :P], torch.stack(kept)]))
    return torch.stack(outs)


CASES = [
    ("tome", {}, 0),
    ("tome", {}, 4),
    ("tome", {"token_order": "original"}, 4),
    ("pagtm", {"token_order": "tome"}, 5),
    ("tofu", {}, 1),  # prune block
    ("tofu", {}, 9),  # MLERP block
    ("pagtm", {}, 0),  # layer 1: feature + position
    ("pagtm", {}, 5),  # layer 6: + penalty + protection
    ("pagtm", {"use_protection": False}, 5),
    ("pagtm", {"use_pos": False, "use_att_penalty": False, "use_protection": False}, 5),
    ("pagtm", {"size_weighted": True, "importance": "mean"}, 3),
]


@pytest.mark.parametrize("method,options,layer", CASES)
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("r,m", [(0.3, 3), (0.5, 7)])
def test_reduce_matches_loop_reference(method, options, layer, seed, r, m):
    depth = 12
    cfg = MergeConfig(method=method, r=r, **options)
    x, extras, state = _case(seed, merged_layers=layer)
    k = int((1 - r) * int(0.2 * 36))
    want = _reference(cfg, layer, m, k, x, extras, state, depth)
    got = method_class(method)(cfg, depth).reduce(x.clone(), extras, state, layer, m, k)
    assert got.shape == (2, P + 36 - m, 8)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_state_updates_match_the_merge():
    cfg = MergeConfig(method="pagtm", r=0.5, record=True)
    x, extras, state = _case(3, merged_layers=4)
    size_before, pos_before = state.size.clone(), state.pos.clone()
    method_class("pagtm")(cfg, 12).reduce(x, extras, state, 4, 6, 3)
    rec = state.history[-1]
    for b in range(2):
        src, dst = rec["src"][b].tolist(), rec["dst"][b].tolist()
        kept = [i for i in range(36) if i not in src]
        assert state.pos[b].tolist() == [int(pos_before[b, i]) for i in kept]  # destinations keep their place
        expect = size_before[b].clone()
        for s, d in zip(src, dst):
            expect[d] += size_before[b, s]
        assert state.size[b].tolist() == [float(expect[i]) for i in kept]
        # protected tokens take no part in this block's merges
        prot = set(rec["protected"][b].nonzero().flatten().tolist())
        assert len(prot) == 3 and not prot & (set(src) | set(dst))
    assert torch.equal(state.size.sum(1), size_before.sum(1))


def test_loop_reference_is_not_trivial():
    """Guard: the reference really depends on position and attention (else it proves little)."""
    x, extras, state = _case(0, merged_layers=5)
    a = _reference(MergeConfig(method="pagtm", r=0.5), 5, 7, 3, x, extras, state, 12)
    b = _reference(MergeConfig(method="pagtm", r=0.5, use_pos=False), 5, 7, 3, x, extras, state, 12)
    c = _reference(MergeConfig(method="tome", r=0.5), 5, 7, 3, x, extras, state, 12)
    assert not torch.allclose(a, b) and not torch.allclose(a, c)


def test_split_alternates_like_tome():
    from pagtm.merging.matching import split_candidates

    src, dst = split_candidates(7, 1, "cpu")
    assert src.tolist() == [[1, 3, 5]] and dst.tolist() == [[0, 2, 4, 6]]
    prot = torch.tensor([[False, True, False, False, True, False, False]])
    src, dst = split_candidates(7, 1, "cpu", prot, 2)
    assert src.tolist() == [[2, 5]] and dst.tolist() == [[0, 3, 6]]


def test_all_pairs_reference_agrees_with_select_pairs():
    from pagtm.merging.matching import select_pairs

    g = torch.Generator().manual_seed(5)
    scores = torch.randn(3, 9, 10, generator=g)
    src, dst = select_pairs(scores, 4)
    for b in range(3):
        best = {i: max(range(10), key=lambda j: float(scores[b, i, j])) for i in range(9)}
        top = sorted(range(9), key=lambda i: -float(scores[b, i, best[i]]))[:4]
        assert src[b].tolist() == top and dst[b].tolist() == [best[i] for i in top]
    assert list(itertools.chain(src.shape)) == [3, 4]


# --- PiToMe and Top-K: their own loops, on random tokens and on real ViT tokens -----------------


def _pitome_reference(cfg, layer, m, x, extras, state, depth):
    """PiToMe: energy over the key-cosine graph (the code's: mean of elu(cos - m) over all tokens;
    the paper's: mean of cos above m over the others). Early blocks (the code's first
    ceil(bsm_fraction L)): all tokens alternately into sources and destinations by energy, the m
    sources with the best closest-destination cosine merge; later blocks: the 2m most energetic,
    each source into its closest destination."""
    margin = cfg.margin * (1 - layer / depth) if cfg.margin_schedule == "linear" else cfg.margin
    all_tokens = layer < math.ceil(cfg.bsm_fraction * depth)
    outs = []
    for b in range(x.shape[0]):
        n = x.shape[1] - P
        toks = [x[b, P + i] for i in range(n)]
        keys = [extras.keys[b, P + i].double() for i in range(n)]
        size = [float(state.size[b, i]) for i in range(n)]

        def cos(i, j):
            return float(keys[i] @ keys[j] / (keys[i].norm() * keys[j].norm()))

        def f(v):
            if cfg.energy == "code":  # elu(v - margin)
                return v - margin if v > margin else cfg.alpha * (math.exp(v - margin) - 1)
            return v if v >= margin else cfg.alpha * (math.exp(v - margin) - 1)

        others = (lambda i: range(n)) if cfg.energy == "code" else (lambda i: (j for j in range(n) if j != i))
        energy = [sum(f(cos(i, j)) for j in others(i)) / n for i in range(n)]
        ranked = sorted(range(n), key=lambda i: -energy[i])
        if not all_tokens:
            ranked = ranked[: 2 * m]
        src, dst = ranked[0::2], ranked[1::2]
        best = {i: max(dst, key=lambda j: cos(i, j)) for i in src}
        src = sorted(src, key=lambda i: -cos(i, best[i]))[:m]
        groups = {j: [j] for j in dst}
        for i in src:
            groups[best[i]].append(i)
        new = list(toks)
        for j, members in groups.items():
            wts = [size[i] for i in members]
            new[j] = sum(wt * toks[i] for wt, i in zip(wts, members)) / sum(wts)
        outs.append(torch.cat([x[b, :P], torch.stack([new[i] for i in range(n) if i not in src])]))
    return torch.stack(outs)


def _topk_reference(cfg, m, x, extras):
    """Top-K: drop the m patch tokens the CLS query attends least (mean over heads); with fuse,
    the (m+1)-th least attended becomes the attention-weighted mean of those m + 1."""
    outs = []
    for b in range(x.shape[0]):
        n = x.shape[1] - P
        toks = [x[b, P + i] for i in range(n)]
        if cfg.importance == "cls":
            att = [float(extras.cls_probs[b, :, P + i].mean()) for i in range(n)]
        else:
            att = [float(extras.probs[b, :, :, P + i].mean()) for i in range(n)]
        ranked = sorted(range(n), key=lambda i: att[i])
        drop = ranked[:m]
        new = list(toks)
        if cfg.fuse:
            group = ranked[: m + 1]
            new[ranked[m]] = sum(att[i] * toks[i] for i in group) / sum(att[i] for i in group)
        outs.append(torch.cat([x[b, :P], torch.stack([new[i] for i in range(n) if i not in drop])]))
    return torch.stack(outs)


NEW_CASES = [
    ("pitome", {}, 0), ("pitome", {}, 6), ("pitome", {"margin_schedule": "constant", "margin": 0.5}, 3),
    ("pitome", {"alpha": 0.5}, 9), ("pitome", {"energy": "paper", "bsm_fraction": 0.0}, 0),
    ("pitome", {"energy": "paper"}, 8), ("pitome", {"bsm_fraction": 1.0}, 10),
    ("topk", {}, 2), ("topk", {"fuse": True}, 2), ("topk", {"importance": "mean"}, 7),
    ("topk", {"importance": "mean", "fuse": True}, 7),
]


def _check(method, options, layer, x, extras, state, m, atol):
    cfg = MergeConfig(method=method, r=0.5, **options)
    n = x.shape[1] - P
    if method == "pitome":
        want = _pitome_reference(cfg, layer, m, x, extras, state, 12)
    else:
        want = _topk_reference(cfg, m, x, extras)
    before = state.size.sum(1).clone()
    got = method_class(method)(cfg, 12).reduce(x.clone(), extras, state, layer, m, 0)
    assert got.shape == (x.shape[0], P + n - m, x.shape[2])
    torch.testing.assert_close(got, want, rtol=1e-5, atol=atol)
    assert torch.equal(state.size.sum(1), before)  # every patch still booked to one token


@pytest.mark.parametrize("method,options,layer", NEW_CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_new_methods_match_loop_reference(method, options, layer, seed):
    x, extras, state = _case(seed, merged_layers=layer)
    _check(method, options, layer, x, extras, state, 7, 1e-5)


def test_new_references_are_not_trivial():
    x, extras, state = _case(0, merged_layers=3)
    cfg = MergeConfig(method="pitome", r=0.5)
    a = _pitome_reference(cfg, 3, 7, x, extras, state, 12)
    b = _reference(MergeConfig(method="tome", r=0.5), 3, 7, 0, x, extras, state, 12)
    assert not torch.allclose(a, b)
    c = _topk_reference(MergeConfig(method="topk", r=0.5), 7, x, extras)
    d = _topk_reference(MergeConfig(method="topk", r=0.5, importance="mean"), 7, x, extras)
    e = _topk_reference(MergeConfig(method="topk", r=0.5, fuse=True), 7, x, extras)
    assert not torch.allclose(c, d) and not torch.allclose(c, e)


# --- every method against a float64 reference of its rule, on real ViT-S/14 tokens -----------------

def _double(real_case):
    x, extras, state = real_case
    probs = extras.probs.double()  # importance taken again from them in float64, as the loops take it
    ex = AttentionExtras(keys=extras.keys.double(), probs=probs, importance=probs.mean(dim=(1, 2)),
                         cls_probs=probs[:, :, 0])
    st = TokenState(size=state.size.double(), pos=state.pos.clone(), assign=state.assign.clone(), grid=state.grid,
                    num_prefix=1)
    return x.double(), ex, st


@pytest.mark.parametrize("method,options,layer", CASES + NEW_CASES)
def test_every_method_merges_as_a_float64_reference_of_its_rule_on_real_tokens(method, options, layer, real_case):
    """In float64 near-ties cannot flip a decision, so the merges must be the rule's exactly. In
    float32 they can, and real tokens differ by CPU: on an AVX2 EPYC two of PiToMe's energies at
    layer 9 lie 7e-9 apart, under float32's 5e-8 error, and trade places as source and
    destination (docs/results.md measures how many pairs float32 turns); random tokens check the
    float32 path above."""
    x, extras, state = _double(real_case)
    n, m, k = x.shape[1] - P, 24, 20
    cfg = MergeConfig(method=method, r=0.5, **options)
    if method in ("pitome", "topk"):
        want = (_pitome_reference(cfg, layer, m, x, extras, state, 12) if method == "pitome"
                else _topk_reference(cfg, m, x, extras))
        k = 0
    else:
        want = _reference(cfg, layer, m, k, x, extras, state, 12)
    got = method_class(method)(cfg, 12).reduce(x.clone(), extras, state, layer, m, k)
    assert got.dtype == torch.float64 and got.shape == (x.shape[0], P + n - m, x.shape[2])
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
