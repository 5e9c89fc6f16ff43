"""Patching DINOv2 ViTs in place: ours and facebookresearch/dinov2's ``DinoVisionTransformer``.

Like ToMe's timm patch, the model's own modules are reused; only each block's ``forward`` is
replaced (an instance attribute, so ``remove`` restores the class method) and a pre-hook on
``patch_embed`` records the patch grid of every input. All blocks share one ``MergeContext``.
"""

from __future__ import annotations

import math
from types import MethodType

from torch import Tensor, nn

from ..models.attention import attend
from .base import ReductionMethod
from .config import MergeConfig
from .registry import method_class
from .schedule import check_feasible, protected_per_layer
from .state import TokenState



def _is_block(m: nn.Module) -> bool:
    return all(hasattr(m, a) for a in ("norm1", "attn", "ls1", "norm2", "mlp", "ls2")) and hasattr(m.attn, "qkv")


def find_vit(model: nn.Module) -> nn.Module:
    """The DINOv2 ViT inside ``model`` (itself, or e.g. SALAD's ``backbone.model``)."""
    for m in model.modules():
        if hasattr(m, "patch_embed") and hasattr(m, "blocks") and any(_is_block(b) for b in m.modules()):
            return m
    raise TypeError(
        f"cannot patch {type(model).__name__}: no DINOv2 ViT found (a module with patch_embed and blocks "
        "having norm1/attn.qkv/ls1/norm2/mlp/ls2). pagtm supports pagtm.models.DinoVisionTransformer and "
        "facebookresearch/dinov2's DinoVisionTransformer (what torch.hub returns), also inside a wrapper."
    )


def patch_size_of(vit: nn.Module) -> int:
    """Side of a patch (upstream stores it as a tuple, some code as an int)."""
    ps = vit.patch_embed.patch_size
    return int(ps[0] if isinstance(ps, tuple) else ps)


def vit_blocks(vit: nn.Module) -> list[nn.Module]:
    """Blocks in execution order (also through upstream BlockChunk lists padded with Identity)."""
    return [m for m in vit.blocks.modules() if _is_block(m)]


class MergeContext:
    """Schedule and token state shared by the blocks of one patched ViT."""

    def __init__(self, cfg: MergeConfig, vit: nn.Module, depth: int):
        self.cfg = cfg
        self.depth = depth
        self.method: ReductionMethod = method_class(cfg.method)(cfg, depth)
        self.num_prefix = getattr(vit, "num_prefix_tokens", 1 + int(getattr(vit, "num_register_tokens", 0) or 0))
        self.patch_size = patch_size_of(vit)
        self.grid: tuple[int, int] | None = None
        self.state: TokenState | None = None
        self.plan: list[int] = []
        self.ks: list[int] = []  # protected tokens per block (PAGTM Eq. 1)
        self.merge_flops: int | None = None  # set to 0 by pagtm.bench.count_flops to count merging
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


def _merging_block_forward(self: nn.Module, x: Tensor) -> Tensor:
    """Block forward with token reduction between the attention residual and the MLP."""
    if not isinstance(x, Tensor):
        raise TypeError("pagtm-patched blocks take a tensor [B, N, C], not a list (nested tensors)")
    ctx: MergeContext = self._pagtm_ctx
    layer: int = self._pagtm_layer
    state = ctx.begin(x) if layer == 0 or ctx.state is None else ctx.state
    m = ctx.plan[layer]
    if m == 0 and not state.merged:
        # Nothing merged yet and nothing to merge here: the unpatched block, bit for bit.
        x = self._pagtm_original_forward(x)
    else:
        request = ctx.method.attention_request(layer) if m > 0 else {}
        bias = state.key_bias() if ctx.cfg.prop_attn and state.merged else None
        out, extras = attend(self.attn, self.norm1(x), bias, **request)
        x = x + self.ls1(out)
        if m > 0 and ctx.merge_flops is not None:
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False) as counter:  # nested: the outer counter sees these too
                x = ctx.method.reduce(x, extras, state, layer, m, ctx.ks[layer])
            ctx.merge_flops += int(counter.get_total_flops())
        elif m > 0:
            x = ctx.method.reduce(x, extras, state, layer, m, ctx.ks[layer])
        x = x + self.ls2(self.mlp(self.norm2(x)))
    state.tokens_per_layer.append(x.shape[1] - state.num_prefix)
    return x


def _record_grid(ctx: MergeContext):
    def hook(_module, args):
        images = args[0]
        if isinstance(images, Tensor) and images.dim() == 4:
            ctx.grid = (images.shape[-2] // ctx.patch_size, images.shape[-1] // ctx.patch_size)

    return hook


def apply_config(model: nn.Module, cfg: MergeConfig) -> nn.Module:
    """Patch the DINOv2 ViT in ``model`` in place with ``cfg``; returns ``model``."""
    vit = find_vit(model)
    remove(model)
    blocks = vit_blocks(vit)
    ctx = MergeContext(cfg, vit, len(blocks))
    for i, blk in enumerate(blocks):
        blk._pagtm_ctx = ctx
        blk._pagtm_layer = i
        blk._pagtm_original_forward = blk.forward
        blk.forward = MethodType(_merging_block_forward, blk)
    vit._pagtm_ctx = ctx
    vit._pagtm_hook = vit.patch_embed.register_forward_pre_hook(_record_grid(ctx))
    return model


def remove(model: nn.Module) -> nn.Module:
    """Undo ``apply``: the model computes exactly as before it was patched."""
    for m in model.modules():
        for attr in ("forward", "_pagtm_original_forward", "_pagtm_ctx", "_pagtm_layer"):
            if attr in m.__dict__:
                delattr(m, attr)
        hook = m.__dict__.pop("_pagtm_hook", None)
        if hook is not None:
            hook.remove()
    return model


def context(model: nn.Module) -> MergeContext | None:
    """The MergeContext of a patched model, or None."""
    try:
        return getattr(find_vit(model), "_pagtm_ctx", None)
    except TypeError:
        return None


def last_state(model: nn.Module) -> TokenState:
    """Token state (sizes, positions, source map) of the last forward pass of a patched model."""
    ctx = context(model)
    if ctx is None or ctx.state is None:
        raise RuntimeError("no token state: call pagtm.apply(model, ...) and run the model first")
    return ctx.state
