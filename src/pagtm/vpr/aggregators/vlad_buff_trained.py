"""VLAD-BuFF (Khaliq et al., ECCV 2024, "Burst-aware Fast Feature Aggregation for Visual Place
Recognition"): the trained aggregator, state-dict compatible with the official checkpoints
(Ahmedest61/VLAD-BuFF, whose code was read for its parameter names, shapes and forward, not copied).

For patch tokens x_i (the backbone's normed output, one per patch, or per merged token of size s_i):

1. x_i <- x_i / ||x_i||; with the pre-pool PCA (the "192PrePool" model): x_i <- P (x_i - mu),
   then normalised again (``aggregator.pca_mean`` [C], ``aggregator.pca_rot`` [d, C]).
2. NetVLAD soft assignment a_ik = softmax_k(w_k . x_i) (``aggregator.conv.weight`` [K, d, 1, 1]).
3. Anti-burst (``aggregator.ab_params`` = (w, b, p), initialised 8, 7, 1): the self-distance
   D_ij = ||x_i - x_j||^2 = 2 cos_ij - 2 negated, i.e. -2 + 2 x_i . x_j; the soft count
   n_i = sum_j s_j sigmoid(w D_ij + b) (the token itself included); a_ik <- a_ik / n_i ** p.
   The per-cluster variant (``aggregator.ab_cc`` [K, 3], the code's ``ab_gen=1``) mixes (w, b, p)
   per token from its soft assignment: (w, b, p)_i = sum_k a_ik ab_cc[k].
4. V_k = sum_i s_i a_ik (x_i - c_k) (``aggregator.centroids`` [K, d]), intra-normalised per
   cluster, flattened, L2-normalised.
5. The whitening PCA after pooling (``WPCA.0.weight`` [P, K d, 1, 1], ``WPCA.0.bias`` [P]): a
   linear map with bias, then L2 normalisation.

Sizes: with ``size_weighted=True`` (the default) a merged token of size s counts as the s patches
it stands for, both as a neighbour in the soft counts and in the sum of step 4: merging identical
tokens leaves the descriptor unchanged, and r = 0 is the unmerged aggregator exactly. With
``size_weighted=False`` every token counts once. Tokens are taken as a set (no 2D grid).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..tokens import TokenSet

# The anti-burst parameters the official training starts from (its --ab_w, --ab_b, --ab_p).
AB_INIT = (8.0, 7.0, 1.0)
# The two DINOv2 ViT-B/14 models its README publishes (torch.hub ``vlad_buff``): name -> options.
PUBLISHED = {
    "dnv2_NV_AB_wpca8192": dict(dim=768, clusters=64, pre_pca=None, post_pca=8192),
    "dnv2_NV_192PCA_AB_wpca4096": dict(dim=768, clusters=64, pre_pca=192, post_pca=4096),
}


class NetVLADBuFF(nn.Module):
    """The ``aggregator.`` part of the checkpoint: pre-pool PCA, NetVLAD assignment, anti-burst."""

    def __init__(self, dim: int = 768, clusters: int = 64, pre_pca: int | None = None, antiburst: bool = True,
                 per_cluster: bool = False):
        super().__init__()
        d = dim if pre_pca is None else pre_pca
        if pre_pca is not None:
            self.pca_mean = nn.Parameter(torch.zeros(dim))
            self.pca_rot = nn.Parameter(torch.zeros(pre_pca, dim))
        self.conv = nn.Conv2d(d, clusters, kernel_size=1, bias=False)
        self.centroids = nn.Parameter(torch.zeros(clusters, d))
        if antiburst:
            self.ab_params = nn.Parameter(torch.tensor(AB_INIT))
            if per_cluster:
                self.ab_cc = nn.Parameter(torch.ones(clusters, 3))
        self.dim, self.clusters, self.pre_pca, self.antiburst, self.per_cluster = dim, clusters, pre_pca, antiburst, per_cluster

    def project(self, x: Tensor) -> Tensor:
        """x: [B, n, C] -> unit tokens [B, n, d] (step 1)."""
        x = F.normalize(x, dim=-1)
        if self.pre_pca is not None:
            x = F.normalize((x - self.pca_mean) @ self.pca_rot.T, dim=-1)
        return x

    def soft_assign(self, x: Tensor) -> Tensor:
        """x: [B, n, d] unit tokens -> a [B, n, K] (step 2)."""
        return (x @ self.conv.weight[:, :, 0, 0].T).softmax(dim=-1)

    def burst_counts(self, x: Tensor, a: Tensor, size: Tensor) -> Tensor:
        """[B, n] n_i ** p of step 3. x: [B, n, d] unit tokens, a: [B, n, K], size: [B, n]."""
        dist = 2 * (x @ x.transpose(1, 2)) - 2  # [B, n, n]: -||x_i - x_j||^2
        if self.per_cluster:
            w, b, p = (a @ self.ab_cc).unbind(-1)  # [B, n] each
            near = torch.sigmoid(dist * w.unsqueeze(-1) + b.unsqueeze(-1))
        else:
            w, b, p = self.ab_params.unbind()
            near = torch.sigmoid(dist * w + b)
        return (near @ size.unsqueeze(-1)).squeeze(-1) ** p

    def forward(self, x: Tensor, size: Tensor) -> Tensor:
        """x: [B, n, C] tokens, size: [B, n] weights -> [B, K d] (steps 1-4)."""
        x = self.project(x)
        a = self.soft_assign(x)
        if self.antiburst:
            a = a / self.burst_counts(x, a, size).unsqueeze(-1)
        a = a * size.unsqueeze(-1)  # [B, n, K]
        v = a.transpose(1, 2) @ x - a.sum(dim=1).unsqueeze(-1) * self.centroids  # sum_i a_ik (x_i - c_k)
        return F.normalize(F.normalize(v, dim=-1).flatten(1), dim=-1)


class VLADBuFF(nn.Module):
    """VLAD-BuFF's head: ``aggregator`` (NetVLAD with anti-burst) and the post-pool ``WPCA``.
    Defaults: the published 64-cluster DINOv2 ViT-B/14 model with a post-pool PCA to 8192.
    TokenSet -> [B, post_pca] (or [B, K d] without WPCA)."""

    name = "vlad-buff-trained"

    def __init__(self, dim: int = 768, clusters: int = 64, pre_pca: int | None = None, post_pca: int | None = 8192,
                 antiburst: bool = True, per_cluster: bool = False, size_weighted: bool = True):
        super().__init__()
        self.aggregator = NetVLADBuFF(dim, clusters, pre_pca, antiburst, per_cluster)
        d = dim if pre_pca is None else pre_pca
        if post_pca is not None:
            self.WPCA = nn.Sequential(nn.Conv2d(clusters * d, post_pca, kernel_size=1))
        self.post_pca, self.size_weighted = post_pca, size_weighted

    @classmethod
    def published(cls, name: str, **kw) -> "VLADBuFF":
        """An untrained head of one published configuration (``PUBLISHED``), e.g. to load a state dict."""
        if name not in PUBLISHED:
            raise ValueError(f"unknown VLAD-BuFF model {name!r}; published: {', '.join(PUBLISHED)}")
        return cls(**PUBLISHED[name], **kw)

    @classmethod
    def from_checkpoint(cls, path: str | Path, size_weighted: bool = True) -> "VLADBuFF":
        """The head of an official VLAD-BuFF checkpoint (the Lightning file its training and
        ``add_pca.py`` save, ``{"state_dict": ...}``, or a bare state dict), loaded strictly; its
        configuration is read from the shapes. The backbone of the same file loads with
        ``pagtm.models.load("dinov2_vitb14", weights=path)``."""
        from ...models.checkpoints import CheckpointError, read_checkpoint

        sd = read_checkpoint(path)
        head = {k: v for k, v in sd.items() if k.startswith("aggregator.")}
        if "aggregator.conv.weight" not in head or "aggregator.centroids" not in head:
            raise CheckpointError(f"{path} has no VLAD-BuFF head (expected aggregator.conv.weight and "
                                  "aggregator.centroids, as the official checkpoints have)")
        wpca = sorted({k.split(".")[0] for k in sd if k.split(".")[0] == "WPCA" or k.startswith("WPCA_")})
        if len(wpca) > 1:
            raise CheckpointError(f"{path} holds several post-pool PCAs ({', '.join(wpca)}); keep one")
        if wpca:  # add_pca.py saves WPCA_<n>.*, torch.hub renames it WPCA.*
            head.update({"WPCA." + k.split(".", 1)[1]: v for k, v in sd.items() if k.split(".")[0] == wpca[0]})
        conv = head["aggregator.conv.weight"]
        if conv.dim() != 4:
            raise CheckpointError(f"{path}: aggregator.conv.weight has shape {tuple(conv.shape)}; the DINOv2 "
                                  "VLAD-BuFF models have a 1x1 Conv2d [clusters, dim, 1, 1]")
        rot = head.get("aggregator.pca_rot")
        post = head.get("WPCA.0.weight")
        model = cls(dim=conv.shape[1] if rot is None else rot.shape[1], clusters=conv.shape[0],
                    pre_pca=None if rot is None else rot.shape[0], post_pca=None if post is None else post.shape[0],
                    antiburst="aggregator.ab_params" in head, per_cluster="aggregator.ab_cc" in head,
                    size_weighted=size_weighted)
        want = model.state_dict()
        unknown = sorted(set(head) - set(want))
        if unknown:
            raise CheckpointError(f"{path}: unexpected key {unknown[0]} in the VLAD-BuFF head (a variant pagtm does "
                                  "not implement: the published models use PCA, NetVLAD, anti-burst and WPCA only)")
        missing = sorted(set(want) - set(head))
        if missing:
            raise CheckpointError(f"{path}: the VLAD-BuFF head lacks {missing[0]}")
        for k, v in want.items():
            if head[k].shape != v.shape:
                raise CheckpointError(f"{path}: {k} has shape {tuple(head[k].shape)}, expected {tuple(v.shape)} "
                                      "for the configuration the other weights give")
        model.load_state_dict({k: head[k].float() for k in want}, strict=True)
        return model.eval()

    def aggregate(self, patches: Tensor, size: Tensor | None = None) -> Tensor:
        """patches: [B, n, C] normed patch tokens, size: [B, n] or None -> [B, D]."""
        if size is None or not self.size_weighted:
            size = torch.ones(patches.shape[:2], dtype=patches.dtype, device=patches.device)
        v = self.aggregator(patches, size.to(patches.dtype))
        if self.post_pca is not None:
            conv = self.WPCA[0]
            v = F.normalize(F.linear(v, conv.weight[:, :, 0, 0], conv.bias), dim=-1)
        return v

    def forward(self, tokens: TokenSet) -> Tensor:
        return self.aggregate(tokens.patches, tokens.size)
