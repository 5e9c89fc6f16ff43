"""Per-image token state carried through the blocks while tokens merge."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass
class TokenState:
    """State of the patch tokens of a batch (prefix tokens, CLS and registers, are not tracked).

    size:   [B, n] how many original patches each current token holds (sums to N per image).
    pos:    [B, n] original patch index (row * W + col) where each current token sits; a
            destination keeps its own position when it absorbs a source.
    assign: [B, N] for every original patch, the index of the current token that holds it
            (the source map: un-merging and merge-group pictures read it).
    grid:   (h, w) patch grid of the input; num_prefix: CLS + register tokens in front.
    """

    size: Tensor
    pos: Tensor
    assign: Tensor
    grid: tuple[int, int]
    num_prefix: int
    merged: bool = False
    tokens_per_layer: list[int] = field(default_factory=list)
    history: list[dict] = field(default_factory=list)

    @classmethod
    def start(cls, batch: int, grid: tuple[int, int], num_prefix: int, device, dtype) -> "TokenState":
        n = grid[0] * grid[1]
        idx = torch.arange(n, device=device).unsqueeze(0).expand(batch, n)
        return cls(
            # float32 whatever the activations: bf16 counts exactly only up to 256 patches
            size=torch.ones(batch, n, device=device, dtype=torch.float32),
            pos=idx.clone(),
            assign=idx.clone(),
            grid=grid,
            num_prefix=num_prefix,
        )

    @property
    def num_patches(self) -> int:
        return self.grid[0] * self.grid[1]

    def key_bias(self) -> Tensor:
        """[B, num_prefix + n] log(size) for proportional attention (prefix tokens have size 1)."""
        return F.pad(self.size.log(), (self.num_prefix, 0))  # log(1) = 0 in front: one op fewer than a cat


def unmerge(tokens: Tensor, assign: Tensor) -> Tensor:
    """Spread merged patch tokens back onto the full grid.

    tokens: [B, n, C] current patch tokens; assign: [B, N] -> [B, N, C], every original patch
    carrying the token it was merged into.
    """
    from .matching import batched_take

    return batched_take(tokens, assign)


def unmerge_to_grid(tokens: Tensor, state: TokenState) -> Tensor:
    """tokens: [B, n, C] -> feature map [B, C, h, w] (for aggregators that need the 2D grid)."""
    full = unmerge(tokens, state.assign)
    h, w = state.grid
    return full.transpose(1, 2).reshape(tokens.shape[0], tokens.shape[-1], h, w)
