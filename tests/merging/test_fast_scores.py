"""PAGTM's pair selection (``PAGTM.select``, torch ops and the C++ pass) against Eq. 5 written out
(``PAGTM.scores``)."""

import pytest
import torch

from pagtm.merging import MergeConfig, matching
from pagtm.merging.methods.pagtm import PAGTM, grid_distance, pair_distance
from pagtm.merging.state import TokenState

VARIANTS = [
    {},
    {"use_protection": False},
    {"use_att_penalty": False, "use_protection": False},
    {"use_feat": False},  # integer distances: many exact ties
    {"use_pos": False},
    {"importance_range": "candidates"},
    {"lambda_feat": 0.2, "lambda_pos": 0.6, "lambda_att": 0.2},
]


@pytest.mark.parametrize("side", [5, 23, 37, 64])
def test_pair_distance_is_exact(side):
    n, B = side * side, 2
    g = torch.Generator().manual_seed(side)
    pos = torch.stack([torch.randperm(n, generator=g) for _ in range(B)])
    src, dst = torch.arange(1, n, 2).expand(B, -1), torch.arange(0, n, 2).expand(B, -1)
    assert torch.equal(pair_distance(pos, side, src, dst), grid_distance(pos, side, src, dst))


def _inputs(seed, dtype, n_side=23, B=2, n=None):
    g = torch.Generator().manual_seed(seed)
    n = n or n_side * n_side - 40
    keys = torch.randn(B, n, 16, generator=g).to(dtype)
    importance = torch.rand(B, n, generator=g).to(dtype)
    state = TokenState.start(B, (n_side, n_side), 1, "cpu", torch.float32)
    state.pos = torch.stack([torch.randperm(n_side * n_side, generator=g)[:n] for _ in range(B)])
    src, dst = matching.split_candidates(n, B, "cpu")
    return keys, importance, state, src, dst


@pytest.mark.parametrize("options", VARIANTS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_select_equals_eq5_in_float64(options, seed):
    cfg = MergeConfig(method="pagtm", r=0.5, **options)
    method = PAGTM(cfg, 12)
    keys, importance, state, src, dst = _inputs(seed, torch.float64)
    for layer in (0, 5):
        want = matching.select_pairs(method.scores(layer, keys, importance, state, src, dst), 40)
        got = method.select(layer, keys, importance, state, src, dst, 40)
        assert torch.equal(_pairs(*want), _pairs(*got)), f"layer {layer}"


def _pairs(src_pick, dst_pick):
    """Chosen (source, destination) pairs of every image as a sorted [B, m] code."""
    return (src_pick * 100000 + dst_pick).sort(dim=1).values


@pytest.mark.parametrize("options", VARIANTS)
def test_select_agrees_with_eq5_on_real_tokens(options, real_case):
    """Real ViT-S keys, attention and a merged state: the same pairs as Eq. 5 (float32)."""
    x, extras, state = real_case
    P = state.num_prefix
    keys, importance = extras.keys[:, P:], extras.importance[:, P:]
    n = keys.shape[1]
    method = PAGTM(MergeConfig(method="pagtm", r=0.5, **options), 12)
    src, dst = matching.split_candidates(n, keys.shape[0], "cpu")
    m = n // 4
    want = _pairs(*matching.select_pairs(method.scores(5, keys, importance, state, src, dst), m))
    got = _pairs(*method.select(5, keys, importance, state, src, dst, m))
    agree = torch.isin(got, want).float().mean().item()
    assert agree >= 0.99, f"only {agree:.3f} of the pairs agree"


def test_select_is_float32_under_bf16_autocast():
    """bf16 activations: scores in float32 (the chosen pairs equal float32 inputs' picks)."""
    cfg = MergeConfig(method="pagtm", r=0.5)
    method = PAGTM(cfg, 12)
    keys, importance, state, src, dst = _inputs(3, torch.float32)
    kb = keys.bfloat16()
    want = _pairs(*method.select(5, kb.float(), importance, state, src, dst, 40))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = _pairs(*method.select(5, kb, importance.bfloat16().float(), state, src, dst, 40))
    assert torch.equal(want, got)


def test_key_cosine_is_float32_under_bf16_autocast():
    """ToMe's key cosine (the base class's scores, which ToFu keeps) scores bf16 keys in float32:
    under autocast the pairs are those of the same keys upcast, and the scores are float32."""
    from pagtm.merging.base import ReductionMethod, cosine_scores

    method = ReductionMethod(MergeConfig(method="tome", r=0.5), 12)
    keys, importance, state, src, dst = _inputs(3, torch.float32)
    kb = keys.bfloat16()
    want = _pairs(*method.select(5, kb.float(), importance, state, src, dst, 40))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert cosine_scores(kb, src, dst).dtype == torch.float32
        got = _pairs(*method.select(5, kb, importance, state, src, dst, 40))
    assert torch.equal(want, got)


def test_reduced_precision_matmul_falls_back_to_exact_distances():
    pos = torch.stack([torch.randperm(529) for _ in range(2)])
    src, dst = torch.arange(1, 529, 2).expand(2, -1), torch.arange(0, 529, 2).expand(2, -1)
    old = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("medium")
        assert torch.equal(pair_distance(pos, 23, src, dst), grid_distance(pos, 23, src, dst))
    finally:
        torch.set_float32_matmul_precision(old)


@pytest.mark.parametrize("kind", ["float32", "bfloat16", "ties"])
@pytest.mark.parametrize("with_bias", [False, True])
def test_select_pairs_equals_the_full_max(kind, with_bias):
    """select_pairs looks the best destination up for the chosen sources only: the same picks as
    one max with indices over every source, ties included (integer scores tie everywhere)."""
    from pagtm.merging.matching import select_pairs

    g = torch.Generator().manual_seed(7)
    scores = torch.randn(4, 40, 37, generator=g)
    if kind == "ties":
        scores = scores.mul(2).round()
    scores = scores.to(torch.bfloat16 if kind == "bfloat16" else torch.float32)
    bias = torch.randn(4, 40, generator=g).to(scores.dtype) if with_bias else None
    best, best_dst = scores.max(dim=-1)
    if bias is not None:
        best = best + bias
    want_src = best.argsort(dim=-1, descending=True)[:, :9]
    src, dst = select_pairs(scores, 9, bias)
    assert torch.equal(src, want_src)
    assert torch.equal(dst, best_dst.gather(1, want_src))
    # and on an expanded (broadcast) score tensor, as the feature-free ablation passes
    flat = scores[:, :1].expand(4, 40, 37)
    src, dst = select_pairs(flat, 9)
    assert torch.equal(dst, flat.max(dim=-1).indices.gather(1, src))


def _grid_distance64(pos_src, pos_dst, width):
    rs, cs = (pos_src // width).double(), (pos_src % width).double()
    rd, cd = (pos_dst // width).double(), (pos_dst % width).double()
    return ((rs[:, :, None] - rd[:, None]) ** 2 + (cs[:, :, None] - cd[:, None]) ** 2).sqrt()


@pytest.mark.parametrize("shape", [(3, 50, 47), (2, 7, 5), (1, 33, 16), (2, 1, 64)])
@pytest.mark.parametrize("terms", ["all", "no cos", "no pos", "no bias"])
def test_pair_best_is_eq5s_row_maximum(kernel, shape, terms):
    """The kernel against Eq. 5's per-source maximum in float64, vector tails included."""
    B, ns, nd = shape
    width = 11  # 121 cells: distinct positions for every token
    g = torch.Generator().manual_seed(ns * nd)
    perm = torch.stack([torch.randperm(width * width, generator=g)[: ns + nd] for _ in range(B)])
    ps, pd = perm[:, :ns], perm[:, ns:]
    cos = None if terms == "no cos" else torch.randn(B, ns, nd, generator=g)
    bias = None if terms == "no bias" else torch.randn(B, nd, generator=g)
    lp = 0.0 if terms == "no pos" else 0.2
    best, arg = kernel.pair_best(cos, ps, pd, width, bias, 0.6, lp, 1e-6)
    s = torch.zeros(B, ns, nd, dtype=torch.float64)
    if lp:
        d = _grid_distance64(ps, pd, width)
        lo, hi = d.amin(dim=(1, 2), keepdim=True), d.amax(dim=(1, 2), keepdim=True)
        s = s - lp * d / (hi - lo + 1e-6)
    if cos is not None:
        s = s + 0.6 * cos.double()
    if bias is not None:
        s = s + bias.double()[:, None]
    assert best.dtype == torch.float32 and arg.dtype == torch.int64 and best.shape == arg.shape == (B, ns)
    assert (best.double() - s.amax(dim=-1)).abs().max() < 1e-5
    top2 = s.topk(min(2, nd), dim=-1).values
    clear = (top2[..., 0] - top2[..., -1] > 1e-5) | (nd == 1)  # rows whose best is not a near tie
    assert torch.equal(arg[clear], s.argmax(dim=-1)[clear])


def test_pair_best_ties_go_to_the_first_destination_as_max(kernel):
    g = torch.Generator().manual_seed(3)
    cos = torch.randint(-2, 3, (4, 40, 37), generator=g).float()  # integers: ties in every row
    ps, pd = torch.arange(40).expand(4, 40), torch.arange(40, 77).expand(4, 37)
    best, arg = kernel.pair_best(cos, ps, pd, 11, None, 1.0, 0.0, 1e-6)
    want = cos.max(dim=-1)
    assert torch.equal(best, want.values) and torch.equal(arg, want.indices)
    _, arg = kernel.pair_best(None, ps, pd, 11, None, 1.0, 0.0, 1e-6)  # every score 0
    assert torch.equal(arg, torch.zeros(4, 40, dtype=torch.long))


def test_pair_best_names_bad_shapes(kernel):
    ps, pd = torch.zeros(2, 5, dtype=torch.long), torch.zeros(2, 4, dtype=torch.long)
    with pytest.raises(RuntimeError, match=r"cos must be float32 \[B, ns, nd\] = \[2, 5, 4\]"):
        kernel.pair_best(torch.zeros(2, 4, 5), ps, pd, 3, None, 1.0, 0.0, 1e-6)
    with pytest.raises(RuntimeError, match=r"dst_bias must be float32 \[B, nd\]"):
        kernel.pair_best(None, ps, pd, 3, torch.zeros(2, 5), 1.0, 0.0, 1e-6)
    with pytest.raises(RuntimeError, match="width must be positive"):
        kernel.pair_best(None, ps, pd, 0, None, 1.0, 0.2, 1e-6)


def _counting_pair_best(monkeypatch):
    from pagtm.kernels import ops

    calls = []
    real = ops.pair_best

    def spy(*args):
        calls.append(True)
        return real(*args)

    monkeypatch.setattr(ops, "pair_best", spy)
    return calls


def _methods(options=None):
    """PAGTM with the fused pair selection, and with the torch ops."""
    from pagtm.kernels import resolve

    cfg = MergeConfig(method="pagtm", r=0.5, **(options or {}))
    return PAGTM(cfg, 12, resolve({"select": "fused"})), PAGTM(cfg, 12, resolve("torch"))


@pytest.mark.parametrize("options", VARIANTS)
@pytest.mark.parametrize("seed", [0, 1])
def test_fused_select_picks_the_torch_ops_pairs(kernel, options, seed, monkeypatch):
    """The kernel's pairs against PAGTM_FUSED_SELECT=0's (float32, random tokens). Without S_feat
    both compute the same float32 operations in the same order: identical, ties included (integer
    distances tie everywhere); with it the cosine's matmul differs (bmm + kernel against baddbmm)
    by rounding only."""
    calls = _counting_pair_best(monkeypatch)
    method, plain = _methods(options)
    keys, importance, state, src, dst = _inputs(seed, torch.float32, B=3)
    for layer in (0, 5):
        got = _pairs(*method.select(layer, keys, importance, state, src, dst, 40))
        want = _pairs(*plain.select(layer, keys, importance, state, src, dst, 40))
        if options.get("use_feat", True):
            assert torch.isin(got, want).float().mean().item() >= 0.98, f"layer {layer}"
        else:
            assert torch.equal(got, want), f"layer {layer}"
    assert calls == [True, True]  # the kernel ran for the fused method only, once per layer


def test_fused_select_agrees_on_real_tokens(kernel, real_case, monkeypatch):
    calls = _counting_pair_best(monkeypatch)
    x, extras, state = real_case
    P = state.num_prefix
    keys, importance = extras.keys[:, P:], extras.importance[:, P:]
    n = keys.shape[1]
    method, plain = _methods()
    src, dst = matching.split_candidates(n, keys.shape[0], "cpu")
    got = _pairs(*method.select(5, keys, importance, state, src, dst, n // 4))
    want = _pairs(*plain.select(5, keys, importance, state, src, dst, n // 4))
    assert calls == [True]
    assert torch.isin(got, want).float().mean().item() >= 0.99
