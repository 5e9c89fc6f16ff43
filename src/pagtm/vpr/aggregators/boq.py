"""BoQ (Ali-bey et al., CVPR 2024): learned queries cross-attending a 3x3-conv feature map.
State-dict compatible with amaralibey/Bag-of-Queries. Its 3x3 convolution needs the 2D grid,
so merged tokens are first un-merged onto it (the paper's future work): every patch position
carries the token it was merged into."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..tokens import TokenSet


class BoQBlock(nn.Module):
    def __init__(self, dim: int, num_queries: int, heads: int):
        super().__init__()
        self.encoder = nn.TransformerEncoderLayer(d_model=dim, nhead=heads, dim_feedforward=4 * dim, batch_first=True, dropout=0.0)
        self.queries = nn.Parameter(torch.randn(1, num_queries, dim))
        self.self_attn = nn.MultiheadAttention(dim, num_heads=heads, batch_first=True)
        self.norm_q = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads=heads, batch_first=True)
        self.norm_out = nn.LayerNorm(dim)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x: [B, n, D] -> (encoded x [B, n, D], query outputs [B, Q, D])."""
        x = self.encoder(x)
        q = self.queries.expand(x.shape[0], -1, -1)
        q = self.norm_q(q + self.self_attn(q, q, q, need_weights=False)[0])
        out = self.cross_attn(q, x, x, need_weights=False)[0]
        return x, self.norm_out(out)


class BoQ(nn.Module):
    """BoQ head. Defaults are the released DINOv2 ViT-B/14 model (768 -> 384, 64 queries, 12288-d)."""

    name = "boq"

    def __init__(self, in_channels: int = 768, proj_channels: int = 384, num_queries: int = 64,
                 num_layers: int = 2, row_dim: int = 32):
        super().__init__()
        self.proj_c = nn.Conv2d(in_channels, proj_channels, kernel_size=3, padding=1)
        self.norm_input = nn.LayerNorm(proj_channels)
        self.boqs = nn.ModuleList(BoQBlock(proj_channels, num_queries, proj_channels // 64) for _ in range(num_layers))
        self.fc = nn.Linear(num_layers * num_queries, row_dim)

    def aggregate(self, grid: Tensor) -> Tensor:
        """grid: [B, C, h, w] -> [B, proj_channels * row_dim]."""
        x = self.norm_input(self.proj_c(grid).flatten(2).transpose(1, 2))
        outs = []
        for block in self.boqs:
            x, out = block(x)
            outs.append(out)
        out = self.fc(torch.cat(outs, dim=1).transpose(1, 2))  # [B, D, row_dim]
        return F.normalize(out.flatten(1), dim=-1)

    def forward(self, tokens: TokenSet) -> Tensor:
        # BoQ's DINOv2 backbone hands over the patch tokens before the final norm.
        return self.aggregate(tokens.to_grid(prenorm=True))
