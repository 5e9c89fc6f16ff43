"""Token reduction for DINOv2 ViTs: PAGTM, ToMe and ToFu on one schedule and one matching skeleton."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from torch import nn

from . import registry
from .config import MergeConfig
from .patch import apply_config, context, find_vit, last_state, remove
from .schedule import check_feasible, protected_count, removals_per_layer
from .state import TokenState, unmerge, unmerge_to_grid



def __getattr__(name: str):
    """``METHODS``: the registered method names, read at every access (registry.py)."""
    if name == "METHODS":
        return registry.names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "METHODS",
    "MergeConfig",
    "TokenState",
    "apply",
    "check_feasible",
    "context",
    "find_vit",
    "last_state",
    "patched",
    "protected_count",
    "removals_per_layer",
    "remove",
    "unmerge",
    "unmerge_to_grid",
]


@contextmanager
def patched(model: nn.Module, method: str = "pagtm", r: float | None = 0.5, kernels=None,
            **options) -> Iterator[nn.Module]:
    """``with pagtm.patched(model, "pagtm", 0.5):`` the model merges tokens inside the block and
    is exactly the original again after it, also when the block raises. ``method="none"``
    (or r = 0 without tokens_per_layer) leaves it unpatched."""
    if method == "none":
        remove(model)
        yield model
        return
    apply(model, method, r, kernels=kernels, **options)
    try:
        yield model
    finally:
        remove(model)


def apply(model: nn.Module, method: str = "pagtm", r: float | None = 0.5, kernels=None, **options) -> nn.Module:
    """Patch ``model`` in place to reduce tokens with ``method`` at ratio ``r``; returns it.

    ``options`` are the fields of :class:`MergeConfig` (e.g. ``lambda_pos=0.3``,
    ``use_protection=False``, ``tokens_per_layer=8``, ``prop_attn=True``). ``pagtm.remove``
    undoes it. Works on pagtm's ViT and facebookresearch/dinov2's, also inside a wrapper.
    ``kernels``: which fast paths run, resolved once here (``pagtm.kernels.resolve``: "auto",
    "torch" for the plain reference, a path name such as "brgemm", a dict, or a policy; None:
    ``$PAGTM_KERNELS`` or "auto"); ``pagtm.context(model).kernels`` reports it. (``pagtm.apply``
    also takes a ``config.json`` of ``pagtm tune``.)
    """
    return apply_config(model, MergeConfig.from_options(method, r, **options), kernels)
