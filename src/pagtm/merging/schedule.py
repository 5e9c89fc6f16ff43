"""How many tokens every block removes, and whether that is possible."""

from __future__ import annotations

import math
from collections.abc import Sequence

from .config import MergeConfig


SCHEDULES = ("blocks", "stages")

# Per token, a block's linear layers cost 4 C^2 MACs before the merge step (qkv and the output
# projection) and 8 C^2 after it (the MLP, ratio 4): the weights of the stage schedule's match.
_BEFORE_MERGE, _AFTER_MERGE = 4, 8


def default_stages(depth: int) -> tuple[int, ...]:
    """EViT's reduction blocks 4, 7 and 10 of 12, at the same fractions of any depth (1-based):
    (8, 14, 20) for 24 blocks, (13, 23, 33) for 40."""
    return tuple(sorted({min(depth, max(1, round(depth * f))) for f in (1 / 3, 7 / 12, 5 / 6)}))


def stage_blocks(cfg: MergeConfig, depth: int) -> tuple[int, ...]:
    """The blocks (1-based) a stage schedule reduces at: ``cfg.stages`` or the depth's default."""
    stages = tuple(cfg.stages) if cfg.stages is not None else default_stages(depth)
    if stages[-1] > depth:
        raise ValueError(f"stages={stages}: block {stages[-1]} is beyond the model's {depth} blocks; use block "
                         f"numbers 1..{depth} (the default for {depth} blocks is {default_stages(depth)})")
    return stages


def linear_saving(plan: Sequence[int]) -> int:
    """Token-weights of linear-layer work a plan (tokens removed per block) saves: a token
    removed in block l skips that block's MLP and both parts of every later block."""
    depth = len(plan)
    return sum(m * (_AFTER_MERGE + (_BEFORE_MERGE + _AFTER_MERGE) * (depth - 1 - layer)) for layer, m in enumerate(plan))


def stage_removals(num_patches: int, depth: int, r: float, stages: Sequence[int]) -> list[int]:
    """Stage schedule: the same m removed at each stage block and none elsewhere, m the integer
    whose linear-layer work is closest to the per-block schedule's at ``r`` (so both cost the
    same FLOPs; attention's quadratic term leaves them within 3% over DINOv2 S to g, 224-518 px,
    r 0.3-0.7). Three stages of 12 blocks at 322 px, r = 0.5: 96 at blocks 4, 7, 10 instead of 22
    in each block."""
    per_block = [math.floor(num_patches * r) // depth] * depth
    unit = linear_saving([1 if layer + 1 in stages else 0 for layer in range(depth)])
    m = (2 * linear_saving(per_block) + unit - 1) // (2 * unit)  # nearest integer, the smaller on a tie
    return [m if layer + 1 in stages else 0 for layer in range(depth)]


def removals_per_layer(cfg: MergeConfig, num_patches: int, depth: int) -> list[int]:
    """Tokens each block removes. Ratio form: M = floor(N r), m = floor(M / L) in every block
    (``schedule="blocks"``, the paper's), or ``schedule="stages"``: :func:`stage_removals`."""
    if cfg.schedule == "stages":
        return stage_removals(num_patches, depth, cfg.r, stage_blocks(cfg, depth))
    if cfg.tokens_per_layer is not None:
        per = cfg.tokens_per_layer
        if isinstance(per, int):
            return [per] * depth
        per = list(per)
        if len(per) != depth:
            raise ValueError(f"tokens_per_layer has {len(per)} entries but the model has {depth} blocks")
        return per
    total = math.floor(num_patches * cfg.r)
    return [total // depth] * depth


def effective_r(cfg: MergeConfig, num_patches: int, depth: int) -> float:
    """r itself, or for ToMe's per-layer form the fraction of patch tokens it removes."""
    if cfg.r is not None:
        return cfg.r
    return sum(removals_per_layer(cfg, num_patches, depth)) / max(num_patches, 1)


def _eq1(r: float, k_max_ratio: float, n: int) -> int:
    """PAGTM Eq. 1: k = floor((1 - r) * k_max), k_max = floor(k_max_ratio * n), never below 0."""
    return max(0, math.floor((1 - r) * math.floor(k_max_ratio * n)))


def protected_count(cfg: MergeConfig, num_patches: int, depth: int) -> int:
    """PAGTM Eq. 1 with N the input's patch count."""
    return _eq1(effective_r(cfg, num_patches, depth), cfg.k_max_ratio, num_patches)


def protected_per_layer(cfg: MergeConfig, num_patches: int, depth: int) -> list[int]:
    """Tokens the method keeps out of the matching in every block (0 where it protects none)."""
    from .registry import method_class

    ks = method_class(cfg.method).protected_per_layer(cfg, num_patches, depth)
    return [k if protects(cfg, layer) else 0 for layer, k in enumerate(ks)]


def eq1_per_layer(cfg: MergeConfig, num_patches: int, depth: int) -> list[int]:
    """PAGTM's k of every block. ``k_max_from="input"`` (default): Eq. 1 with N the input's patch
    count, the same k in every block; ``"layer"``: k_max from the tokens entering each block."""
    if cfg.k_max_from == "input":
        return [protected_count(cfg, num_patches, depth)] * depth
    out, n, r = [], num_patches, effective_r(cfg, num_patches, depth)
    for m in removals_per_layer(cfg, num_patches, depth):
        out.append(_eq1(r, cfg.k_max_ratio, n))
        n -= m
    return out


def protects(cfg: MergeConfig, layer: int) -> bool:
    """Whether block ``layer`` (0-based) protects tokens."""
    from .registry import method_class

    return method_class(cfg.method).protects(cfg, layer)


def _first_violation(cfg: MergeConfig, num_patches: int, depth: int):
    from .registry import method_class

    method = method_class(cfg.method)
    plan = removals_per_layer(cfg, num_patches, depth)
    ks = protected_per_layer(cfg, num_patches, depth)
    n = num_patches
    for layer, m in enumerate(plan):
        kk = ks[layer]
        avail = method.max_removals(n, kk)
        if m > avail:
            return plan, (layer, m, avail, n, kk)
        n -= m
    return plan, None


def _per_layer_hint(cfg: MergeConfig, num_patches: int, depth: int) -> str:
    """'; at this input size tokens_per_layer <= T works' for the largest constant T that does."""
    ok = [t for t in range(num_patches // depth + 1)
          if t * depth < num_patches and _first_violation(cfg.with_(tokens_per_layer=t), num_patches, depth)[1] is None]
    return f"; at this input size tokens_per_layer <= {max(ok)} works" if ok else ""


def check_feasible(cfg: MergeConfig, num_patches: int, depth: int) -> list[int]:
    """Removals per layer, after checking that every block has enough sources to merge.

    For bipartite matching, sources are half of the mergeable (unprotected) patch tokens, so a
    block with n patch tokens and k protected can remove at most floor((n - k) / 2) (each method
    says its own limit: ``max_removals``). Raises, naming the largest r that would work, instead
    of silently merging fewer tokens.
    """
    from .registry import method_class

    for name, opt in method_class(cfg.method).options.items():
        opt.check_depth(name, cfg.options[name], depth)
    plan = removals_per_layer(cfg, num_patches, depth)
    if sum(plan) >= num_patches:
        raise ValueError(
            f"{cfg.method}: tokens_per_layer={cfg.tokens_per_layer!r} removes {sum(plan)} tokens over {depth} blocks, "
            f"but the input has only {num_patches} patch tokens{_per_layer_hint(cfg, num_patches, depth)}"
        )
    plan, bad = _first_violation(cfg, num_patches, depth)
    if bad is None:
        return plan
    layer, m, avail, n, kk = bad
    hint = "" if cfg.r is not None else _per_layer_hint(cfg, num_patches, depth)
    if cfg.r is not None:
        ok = [
            x / 100
            for x in range(100)
            if _first_violation(cfg.with_(r=x / 100), num_patches, depth)[1] is None
        ]
        hint = f"; at this input size r <= {max(ok):.2f} works"
    raise ValueError(
        f"{cfg.method}: block {layer + 1} must remove {m} tokens but only {avail} of its {n} patch "
        f"tokens can be removed ({kk} protected){hint}. Lower r or tokens_per_layer, or use a larger image."
    )
