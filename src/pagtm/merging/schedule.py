"""How many tokens every block removes, and whether that is possible."""

from __future__ import annotations

import math
from .config import MergeConfig


def removals_per_layer(cfg: MergeConfig, num_patches: int, depth: int) -> list[int]:
    """Tokens each block removes. Ratio form: M = floor(N r), m = floor(M / L) in every block."""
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
