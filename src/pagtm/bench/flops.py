"""FLOPs of a (patched) DINOv2 ViT, counted by ``torch.utils.flop_counter``.

torch 2.13 on CPU runs SDPA as ``aten._scaled_dot_product_flash_attention_for_cpu``, which the
flop counter has no formula for (it would report attention as free). We register the same
formula torch uses for the other SDPA kernels: QK^T and PV, 2 FLOPs per multiply-accumulate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode, flop_registry, register_flop_formula, sdpa_flop_count

from .. import merging
from ..merging.hosts import find_host

aten = torch.ops.aten
_CPU_FLASH = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu", None)


if _CPU_FLASH is not None:
    if _CPU_FLASH.default not in flop_registry and _CPU_FLASH not in flop_registry:

        @register_flop_formula(_CPU_FLASH)
        def _cpu_flash_flop(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
            return sdpa_flop_count(query_shape, key_shape, value_shape)


if aten.baddbmm_ not in flop_registry:
    # In-place baddbmm (PAGTM's fused pair scores) costs what baddbmm costs; the counter only knows the latter.
    @register_flop_formula(aten.baddbmm_)
    def _baddbmm_inplace_flop(self_shape, a_shape, b_shape, out_shape=None, **kwargs) -> int:
        return 2 * a_shape[0] * a_shape[1] * a_shape[2] * b_shape[2]


_LINEAR_OPS = ("addmm", "mm")
_CONV_OPS = ("convolution", "_convolution")


@dataclass
class FlopReport:
    """FLOPs of one forward pass (2 per multiply-accumulate), split by where they happen.

    linear: all nn.Linear layers (qkv, proj, MLP); patch_embed: the 14x14 convolution;
    attention: Q K^T and P V (SDPA or the explicit path); merge: the token-reduction step
    itself (similarity matrices); total: everything the counter sees.
    """

    total: int
    linear: int
    patch_embed: int
    attention: int
    merge: int
    batch: int
    by_op: dict = field(default_factory=dict)

    def gflops(self) -> float:
        """Full GFLOPs per image."""
        return self.total / self.batch / 1e9

    def paper_gmacs(self, include_merge: bool = True) -> float:
        """GMACs per image of linear layers, patch embedding and (by default) merging, without
        the attention matmuls: fvcore-style counting, which skips fused attention kernels (see
        docs/reports/efficiency.md). The paper's rows count no merge step: ``include_merge=False``."""
        merge = self.merge if include_merge else 0
        return (self.linear + self.patch_embed + merge) / 2 / self.batch / 1e9

    def merge_gmacs(self) -> float:
        """GMACs per image of the merging step alone (its similarity matrices)."""
        return self.merge / 2 / self.batch / 1e9


def _op_name(op) -> str:
    return str(op).split(".")[1] if "." in str(op) else str(op)


@torch.no_grad()
def count_flops(model: torch.nn.Module, images: torch.Tensor) -> FlopReport:
    """Count one forward of ``model.forward_features(images)``, merging step included."""
    from dataclasses import replace

    from ..kernels.policy import DTYPES
    from ..merging import context

    ctx = context(model)
    merge = 0
    kernels = None
    if ctx is not None:  # count the reduction steps apart, without a branch in the block forward
        # the C++ kernels are opaque to the counter: count the torch ops of the same maths
        kernels = ctx.kernels
        ctx.kernels = ctx.method.kernels = replace(kernels, attention={d: "torch" for d in DTYPES}, select="torch",
                                                   merge="torch")
        reduce = ctx.method.reduce

        def counted(*args):
            nonlocal merge
            with FlopCounterMode(display=False) as inner:  # nested: the outer counter sees these too
                out = reduce(*args)
            merge += int(inner.get_total_flops())
            return out

        ctx.method.reduce = counted
    try:
        with FlopCounterMode(display=False) as counter:
            model.forward_features(images)
    finally:
        if ctx is not None:
            del ctx.method.reduce
            ctx.kernels = ctx.method.kernels = kernels
    by_op: dict[str, int] = {}
    for op, n in counter.get_flop_counts()["Global"].items():
        by_op[_op_name(op)] = by_op.get(_op_name(op), 0) + int(n)
    total = int(counter.get_total_flops())
    linear = sum(by_op.get(k, 0) for k in _LINEAR_OPS)
    conv = sum(by_op.get(k, 0) for k in _CONV_OPS)
    return FlopReport(total=total, linear=linear, patch_embed=conv, attention=total - linear - conv - merge,
                      merge=merge, batch=images.shape[0], by_op=by_op)


def equal_flops_size(model: nn.Module, size: int, method: str, r: float, **options) -> int:
    """The input side on the patch grid, at most ``size``, at which the unreduced ``model`` costs
    the FLOPs closest to ``method`` at ``r`` and ``size`` (full count, attention included)."""
    host = find_host(model)
    patch = host.patch_size()
    device = next(model.parameters()).device
    with merging.patched(model, method, r, **options):
        target = count_flops(model, torch.zeros(1, 3, size, size, device=device)).gflops()
    merging.remove(model)
    sides = range(patch, size + 1, patch)
    cost = {s: count_flops(model, torch.zeros(1, 3, s, s, device=device)).gflops() for s in sides}
    return min(sides, key=lambda s: (abs(cost[s] - target), -s))
