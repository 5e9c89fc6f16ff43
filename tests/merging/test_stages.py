"""Stage schedules: a few reducing blocks with the per-block schedule's FLOPs."""

import math

import pytest
import torch

import pagtm
from pagtm.merging import MergeConfig, check_feasible
from pagtm.merging.schedule import default_stages, removals_per_layer
from tests.conftest import images


def _linear_cost(plan, n):
    """Linear-layer MACs / C^2 of a ViT with n patch tokens (+ CLS) under ``plan``, block by block:
    qkv + projection (4 C^2 per token) on the tokens entering, the MLP (8 C^2) on those leaving."""
    cost, tokens = 0, n + 1
    for m in plan:
        cost += 4 * tokens
        tokens -= m
        cost += 8 * tokens
    return cost


def _reference_plan(n, depth, r, stages):
    """The definition: m at every stage block, the m (smallest on a tie) whose linear cost is closest
    to the per-block schedule's, found by trying every m."""
    target = _linear_cost([math.floor(n * r) // depth] * depth, n)
    plans = [[m if b + 1 in stages else 0 for b in range(depth)] for m in range(n // len(stages))]
    return min(plans, key=lambda p: (abs(_linear_cost(p, n) - target), p[stages[0] - 1]))


def _full_macs(plan, n, dim):
    """Every matmul of the ViT (linear layers and attention's QK^T and PV), per image."""
    cost, tokens = 0, n + 1
    for m in plan:
        cost += 4 * tokens * dim * dim + 2 * tokens * tokens * dim
        tokens -= m
        cost += 8 * tokens * dim * dim
    return cost


def test_default_stages_are_evits_blocks_at_every_depth():
    assert default_stages(12) == (4, 7, 10)
    assert default_stages(24) == (8, 14, 20) and default_stages(40) == (13, 23, 33)


@pytest.mark.parametrize("depth,dim", [(12, 384), (12, 768), (24, 1024), (40, 1536)])
@pytest.mark.parametrize("side", [224, 322, 518])
@pytest.mark.parametrize("r", [0.3, 0.5, 0.7])
def test_stage_plan_follows_its_definition_and_the_per_block_flops(depth, dim, side, r):
    n = (side // 14) ** 2
    cfg = MergeConfig("tome", r, schedule="stages")
    plan = removals_per_layer(cfg, n, depth)
    assert plan == _reference_plan(n, depth, r, default_stages(depth))
    blocks = removals_per_layer(MergeConfig("tome", r), n, depth)
    assert abs(_full_macs(plan, n, dim) / _full_macs(blocks, n, dim) - 1) < 0.03
    assert sum(1 for m in plan if m) == 3


def test_the_numbers_of_the_docs():
    plan = removals_per_layer(MergeConfig("pagtm", 0.5, schedule="stages"), 529, 12)
    assert plan == [0, 0, 0, 96, 0, 0, 96, 0, 0, 96, 0, 0]
    explicit = removals_per_layer(MergeConfig("pagtm", 0.5, schedule="stages", stages=(3, 6, 9)), 529, 12)
    assert explicit == _reference_plan(529, 12, 0.5, (3, 6, 9)) and explicit[2] > 0 and explicit[3] == 0


@pytest.mark.parametrize("method,options", [("tome", {}), ("tofu", {}), ("pitome", {}), ("topk", {}),
                                            ("pagtm", {"use_protection": False})])
def test_a_stage_schedule_is_the_per_block_machinery_at_its_plan(vits14, method, options):
    """Patched with schedule='stages', the model merges exactly as with that plan given block by
    block (tokens_per_layer): same features, same token state; blocks before the first stage are
    the unpatched blocks. (PAGTM's protection reads r, which the per-layer form has not: below.)"""
    x = images(0, 2, 224)
    cfg = MergeConfig(method, 0.5, schedule="stages", **options)
    plan = check_feasible(cfg, 256, 12)
    with torch.no_grad():
        with pagtm.patched(vits14, method, 0.5, schedule="stages", **options):
            a = vits14.forward_features(x)["x_norm_clstoken"]
            sa = pagtm.last_state(vits14)
        with pagtm.patched(vits14, method, tokens_per_layer=plan, r=None, **options):
            b = vits14.forward_features(x)["x_norm_clstoken"]
            sb = pagtm.last_state(vits14)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert sa.tokens_per_layer == sb.tokens_per_layer == [256] * 3 + [212] * 3 + [168] * 3 + [124] * 3
    torch.testing.assert_close(sa.size, sb.size, rtol=0, atol=0)
    assert torch.equal(sa.assign, sb.assign)
    assert sa.size.sum(-1).eq(256).all()  # every patch still counted once


def test_pagtm_protects_eq1s_k_of_r_at_its_stage_blocks(vits14):
    """Eq. 1 with the r asked for (k = floor((1 - r) floor(k_max_ratio N))), in every stage block
    from layer 3 on: the same k as the per-block schedule at that r."""
    from pagtm.merging import patch
    from pagtm.merging.schedule import protected_count

    with torch.no_grad(), pagtm.patched(vits14, "pagtm", 0.5, schedule="stages", record=True):
        vits14.forward_features(images(0, 1, 224))
        ctx = patch.context(vits14)
    k = protected_count(MergeConfig("pagtm", 0.5), 256, 12)
    assert k > 0 and [ctx.ks[b - 1] for b in (4, 7, 10)] == [k, k, k]


def test_stage_schedules_refuse_what_cannot_work():
    with pytest.raises(ValueError, match="schedule must be"):
        MergeConfig("tome", 0.5, schedule="layers")
    with pytest.raises(ValueError, match="pass schedule='stages' too"):
        MergeConfig("tome", 0.5, stages=(3, 6, 9))
    with pytest.raises(ValueError, match="increasing block numbers"):
        MergeConfig("tome", 0.5, schedule="stages", stages=(6, 3))
    with pytest.raises(ValueError, match="increasing block numbers"):
        MergeConfig("tome", 0.5, schedule="stages", stages=(0, 3))
    with pytest.raises(ValueError, match="tokens_per_layer"):
        MergeConfig("tome", None, tokens_per_layer=8, schedule="stages")
    with pytest.raises(ValueError, match="beyond the model's 12 blocks"):
        check_feasible(MergeConfig("tome", 0.5, schedule="stages", stages=(4, 8, 13)), 529, 12)
    with pytest.raises(ValueError, match=r"r <= 0\.\d+ works"):  # the last stage runs out of sources
        check_feasible(MergeConfig("tome", 0.9, schedule="stages"), 256, 12)


def test_per_block_keys_stay_those_without_a_schedule():
    """The cache key of the paper's schedule has no schedule fields (older entries stay valid); a
    stage schedule's has both."""
    assert "schedule" not in MergeConfig("pagtm", 0.5).key()
    assert MergeConfig("pagtm", 0.5, schedule="stages").key()["schedule"] == "stages"
    assert MergeConfig("pagtm", 0.5, schedule="stages").with_(r=0.3).schedule == "stages"
