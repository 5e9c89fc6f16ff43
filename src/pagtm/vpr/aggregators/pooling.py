"""Training-free global descriptors: CLS, mean and GeM pooling of patch tokens."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..tokens import TokenSet


class CLS(nn.Module):
    """The normed CLS token. -> [B, C]"""

    name = "cls"

    def forward(self, tokens: TokenSet) -> Tensor:
        return tokens.cls


def _weights(tokens: TokenSet, size_weighted: bool) -> Tensor:
    """[B, n, 1]: how much each token counts (its size, so a merged token speaks for its patches)."""
    w = tokens.size if size_weighted else torch.ones_like(tokens.size)
    return (w / w.sum(dim=1, keepdim=True)).unsqueeze(-1)


class MeanPool(nn.Module):
    """Mean of the patch tokens; ``size_weighted`` averages over original patches instead. -> [B, C]"""

    name = "mean"

    def __init__(self, size_weighted: bool = False):
        super().__init__()
        self.size_weighted = size_weighted

    def forward(self, tokens: TokenSet) -> Tensor:
        return (tokens.patches * _weights(tokens, self.size_weighted)).sum(dim=1)


class GeM(nn.Module):
    """Generalised mean (Radenovic et al.) of the patch tokens, p = 3, values clamped at eps. -> [B, C]"""

    name = "gem"

    def __init__(self, p: float = 3.0, eps: float = 1e-6, size_weighted: bool = False):
        super().__init__()
        self.p, self.eps, self.size_weighted = p, eps, size_weighted

    def forward(self, tokens: TokenSet) -> Tensor:
        x = tokens.patches.clamp(min=self.eps).pow(self.p)
        return (x * _weights(tokens, self.size_weighted)).sum(dim=1).pow(1.0 / self.p)
