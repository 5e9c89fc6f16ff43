"""SALAD (Izquierdo & Civera, CVPR 2024): optimal-transport assignment of tokens to clusters with
a dust bin, plus a global-token branch. State-dict compatible with serizba/salad's aggregator;
tokens are taken as a set, so merged tokens need no 2D grid (1x1 convs act per token)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.flop_counter import FlopCounterMode

from ..tokens import TokenSet


def sinkhorn_log(scores: Tensor, log_a: Tensor, log_b: Tensor, iters: int) -> Tensor:
    """Log-space Sinkhorn: scores [B, M, N], marginals log_a [B, M], log_b [B, N] -> log plan."""
    u, v = torch.zeros_like(log_a), torch.zeros_like(log_b)
    for _ in range(iters):
        u = log_a - torch.logsumexp(scores + v.unsqueeze(1), dim=2)
        v = log_b - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
    return scores + u.unsqueeze(2) + v.unsqueeze(1)


def optimal_transport_with_dustbin(scores: Tensor, dust: Tensor, iters: int = 3) -> Tensor:
    """scores: [B, m, n] cluster-token scores -> [B, m + 1, n] log assignment (scaled by m + n).

    Clusters get mass 1 each, the dust bin n - m, tokens 1 each (all over m + n): this needs
    more tokens than clusters.
    """
    b, m, n = scores.shape
    if n <= m:
        raise ValueError(
            f"SALAD needs more tokens than clusters: {n} tokens for {m} clusters (the dust bin gets mass n - m). "
            "Lower r, use a larger image, or an aggregator that takes few tokens"
        )
    couplings = torch.cat([scores, dust.to(scores).expand(b, 1, n)], dim=1)
    norm = -math.log(m + n)
    log_a = torch.full((b, m + 1), norm, device=scores.device, dtype=scores.dtype)
    log_a[:, -1] = math.log(n - m) + norm
    log_b = torch.full((b, n), norm, device=scores.device, dtype=scores.dtype)
    return sinkhorn_log(couplings, log_a, log_b, iters) - norm


class SALAD(nn.Module):
    """SALAD head. Defaults are the released DINOv2 ViT-B/14 model (768 channels, 64 x 128 + 256)."""

    name = "salad"

    def __init__(self, num_channels: int = 768, num_clusters: int = 64, cluster_dim: int = 128,
                 token_dim: int = 256, dropout: float = 0.3, sinkhorn_iters: int = 3):
        super().__init__()
        self.num_clusters, self.cluster_dim, self.sinkhorn_iters = num_clusters, cluster_dim, sinkhorn_iters
        drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.token_features = nn.Sequential(nn.Linear(num_channels, 512), nn.ReLU(), nn.Linear(512, token_dim))
        self.cluster_features = nn.Sequential(nn.Conv2d(num_channels, 512, 1), drop, nn.ReLU(), nn.Conv2d(512, cluster_dim, 1))
        self.score = nn.Sequential(nn.Conv2d(num_channels, 512, 1), drop, nn.ReLU(), nn.Conv2d(512, num_clusters, 1))
        self.dust_bin = nn.Parameter(torch.tensor(1.0))

    @classmethod
    def from_checkpoint(cls, path, prefix: str = "aggregator.") -> "SALAD":
        """The SALAD head of a VPR checkpoint: serizba/salad's Lightning checkpoint, and CliqueMining's
        (the same architecture with other training), whose head sits under ``aggregator.``; its
        sizes are read from the weights. The backbone of the same file loads with
        ``pagtm.models.load(name, weights=path)``."""
        from ...models.checkpoints import CheckpointError, read_checkpoint

        sd = {k[len(prefix):]: v for k, v in read_checkpoint(path).items() if k.startswith(prefix)}
        if "score.3.weight" not in sd:
            raise CheckpointError(f"{path} has no SALAD head under {prefix!r} (expected {prefix}score.3.weight)")
        head = cls(num_channels=sd["token_features.0.weight"].shape[1], num_clusters=sd["score.3.weight"].shape[0],
                   cluster_dim=sd["cluster_features.3.weight"].shape[0], token_dim=sd["token_features.2.weight"].shape[0])
        head.load_state_dict(sd, strict=True)
        return head.eval()

    def aggregate(self, patches: Tensor, cls: Tensor) -> Tensor:
        """patches: [B, n, C], cls: [B, C] -> [B, num_clusters * cluster_dim + token_dim]."""
        x = patches.transpose(1, 2).unsqueeze(-1)  # [B, C, n, 1]: 1x1 convs act per token
        f = self.cluster_features(x).flatten(2)  # [B, l, n]
        p = self.score(x).flatten(2)  # [B, m, n]
        t = self.token_features(cls)
        p = optimal_transport_with_dustbin(p, self.dust_bin, self.sinkhorn_iters).exp()[:, :-1]  # drop dust bin
        v = torch.einsum("bln,bmn->blm", f, p)  # [B, l, m]
        v = F.normalize(v, dim=1).flatten(1)
        return F.normalize(torch.cat([F.normalize(t, dim=-1), v], dim=-1), dim=-1)

    def forward(self, tokens: TokenSet) -> Tensor:
        return self.aggregate(tokens.patches, tokens.cls)


@torch.no_grad()
def salad_head_gmacs(num_tokens: int, channels: int = 768) -> float:
    """GMACs of SALAD's head (1x1-conv score and cluster MLPs on every patch token, MLP on the
    CLS token) for ``num_tokens`` patch tokens: what the paper's SALAD row adds to the backbone."""
    head = SALAD(num_channels=channels).eval()
    with FlopCounterMode(display=False) as counter:
        head.aggregate(torch.zeros(1, num_tokens, channels), torch.zeros(1, channels))
    return counter.get_total_flops() / 2 / 1e9
