"""Patching DINOv2 ViTs in place, whatever library built them (see ``hosts``).

Like ToMe's timm patch, the model's own modules are reused; only each block's ``forward`` is
replaced (an instance attribute, so ``remove`` restores the class method) and a pre-hook on
the patch embedding records the patch grid of every input. All blocks share one ``MergeContext``.
"""

from __future__ import annotations

import math
from types import MethodType

from torch import Tensor, nn

from ..kernels.policy import KernelPolicy, resolve as resolve_kernels
from .attention import attention
from .base import ReductionMethod
from .config import MergeConfig
from .hosts import BlockParts, Host, PatchError, find_host
from .registry import method_class
from .schedule import check_feasible, protected_per_layer
from .state import TokenState


def find_vit(model: nn.Module) -> nn.Module:
    """The DINOv2 ViT inside ``model`` (itself, or e.g. SALAD's ``backbone.model``)."""
    return find_host(model).vit


class MergeContext:
    """Schedule and token state shared by the blocks of one patched ViT."""

    def __init__(self, cfg: MergeConfig, host: Host, depth: int, kernels: KernelPolicy):
        self.cfg = cfg
        self.depth = depth
        self.host = host
        self.kernels = kernels  # resolved once; runs and reports every fast path of this patch
        self.method: ReductionMethod = method_class(cfg.method)(cfg, depth, kernels)
        self.num_prefix = host.num_prefix()
        self.patch_size = host.patch_size()
        self.grid: tuple[int, int] | None = None
        self.state: TokenState | None = None
        self.plan: list[int] = []
        self.ks: list[int] = []  # protected tokens per block (PAGTM Eq. 1)
        self._plans: dict[int, tuple[list[int], list[int]]] = {}  # patch count -> (removals, protected) per block

    def begin(self, x: Tensor) -> TokenState:
        """Fresh state for a new batch x: [B, P + N, C] entering block 1."""
        B, T, _ = x.shape
        n = T - self.num_prefix
        grid = self.grid
        if grid is None or grid[0] * grid[1] != n:
            side = math.isqrt(n)
            if side * side != n:
                raise RuntimeError(
                    f"cannot tell the patch grid of {n} patch tokens; call the model (or its patch_embed) "
                    "on the image so pagtm sees its size"
                )
            grid = (side, side)
        if n not in self._plans:
            self._plans[n] = (check_feasible(self.cfg, n, self.depth), protected_per_layer(self.cfg, n, self.depth))
        self.plan, self.ks = self._plans[n]
        self.state = TokenState.start(B, grid, self.num_prefix, x.device, x.dtype)
        return self.state


def _merging_block_forward(self: nn.Module, *args, **kwargs):
    """Block forward with token reduction between the attention residual and the MLP."""
    ctx: MergeContext = self._pagtm_ctx
    x = ctx.host.hidden_states(args, kwargs)
    layer: int = self._pagtm_layer
    state = ctx.begin(x) if layer == 0 or ctx.state is None else ctx.state
    m = ctx.plan[layer]
    if m == 0 and not state.merged:
        # Nothing merged yet and nothing to merge here: the unpatched block, bit for bit.
        out = self._pagtm_original_forward(*args, **kwargs)
        state.tokens_per_layer.append((out[0] if isinstance(out, tuple) else out).shape[1] - state.num_prefix)
        return out
    parts: BlockParts = self._pagtm_parts
    request = ctx.method.attention_request(layer) if m > 0 else {}
    bias = state.key_bias() if ctx.cfg.prop_attn and state.merged else None
    out, extras = attention(*parts.qkv(parts.norm1(x)), bias, kernels=ctx.kernels, **request)
    x = x + parts.ls1(parts.proj(out))
    if m > 0:
        x = ctx.method.reduce(x, extras, state, layer, m, ctx.ks[layer])
    x = x + parts.ls2(parts.mlp(parts.norm2(x)))
    state.tokens_per_layer.append(x.shape[1] - state.num_prefix)
    return ctx.host.block_output(x)


def _record_grid(ctx: MergeContext):
    def hook(_module, args):
        images = args[0]
        if isinstance(images, Tensor) and images.dim() == 4:
            ctx.grid = (images.shape[-2] // ctx.patch_size, images.shape[-1] // ctx.patch_size)

    return hook


def uses_kernels(cfg: MergeConfig, depth: int) -> tuple[bool, bool]:
    """(needs PAGTM's explicit attention in some block, its fused pair selection rounds
    differently from the torch ops, so cache keys record it) for ``cfg``. Every method's pair
    selection has a fused pass (the policy's ``select``); only such a one changes numbers."""
    cls = method_class(cfg.method)
    method = cls(cfg, depth)
    attention = any(method.attention_request(layer)["return_importance"] for layer in range(depth))
    return attention, cls.fused_selection


def apply_config(model: nn.Module, cfg: MergeConfig, kernels: str | dict | KernelPolicy | None = None) -> nn.Module:
    """Patch the DINOv2 ViT in ``model`` in place with ``cfg``; returns ``model``. ``kernels``:
    which fast paths run (:func:`pagtm.kernels.resolve`: "auto", "torch", a path name, a dict, or
    a resolved policy), resolved here once for the model's device."""
    remove(model)
    host = find_host(model)
    host.check()
    vit = host.vit
    blocks = host.blocks()
    if not isinstance(kernels, KernelPolicy):
        needs_attention, _ = uses_kernels(cfg, len(blocks))
        device = next(vit.parameters()).device
        # "auto" never makes a frame wait for the C++ compiler (pagtm.kernels.build.ops_nowait)
        kernels = resolve_kernels(kernels, device, needs_attention, needs_select=True, wait=False)
    ctx = MergeContext(cfg, host, len(blocks), kernels)
    for i, blk in enumerate(blocks):
        blk._pagtm_ctx = ctx
        blk._pagtm_layer = i
        blk._pagtm_parts = host.parts(blk, i)
        blk._pagtm_original_forward = blk.forward
        blk.forward = MethodType(_merging_block_forward, blk)
    vit._pagtm_ctx = ctx
    vit._pagtm_hooks = [
        host.patch_embed().register_forward_pre_hook(_record_grid(ctx)),
        vit.register_forward_pre_hook(lambda _m, args, kwargs: host.check_call(args, kwargs), with_kwargs=True),
    ]
    return model


def remove(model: nn.Module) -> nn.Module:
    """Undo ``apply``: the model computes exactly as before it was patched."""
    for m in model.modules():
        for attr in ("forward", "_pagtm_original_forward", "_pagtm_ctx", "_pagtm_layer", "_pagtm_parts"):
            if attr in m.__dict__:
                delattr(m, attr)
        for hook in m.__dict__.pop("_pagtm_hooks", ()):
            hook.remove()
    return model


def context(model: nn.Module) -> MergeContext | None:
    """The MergeContext of a patched model, or None."""
    try:
        return getattr(find_vit(model), "_pagtm_ctx", None)
    except PatchError:
        return None


def last_state(model: nn.Module) -> TokenState:
    """Token state (sizes, positions, source map) of the last forward pass of a patched model."""
    ctx = context(model)
    if ctx is None or ctx.state is None:
        raise RuntimeError("no token state: call pagtm.apply(model, ...) and run the model first")
    return ctx.state
