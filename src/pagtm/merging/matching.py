"""The matching skeleton shared by ToMe, ToFu and PAGTM (bipartite, as in ToMe's merge.py).

Pure functions on tensors. The caller supplies which tokens may merge and a score for every
(source, destination) pair; this module picks the pairs and returns a closure that merges any
per-token tensor accordingly. Only gather/scatter_add/sort are used (no scatter_reduce 'mean'),
so the merge exports to ONNX.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


def split_candidates(
    n: int, batch: int, device, protected: Tensor | None = None, k: int = 0
) -> tuple[Tensor, Tensor]:
    """Alternate the mergeable tokens, in their current order, into destinations and sources.

    protected: [B, n] bool marking the k tokens (same k in every image) kept out of both sets.
    Returns (src_idx [B, ns], dst_idx [B, nd]) token indices; the even-ranked candidates are
    destinations and the odd-ranked ones sources, as ToMe's split falls for a CLS-only ViT
    (CLS sits at index 0 of ToMe's source set, so patch 0 is a destination).
    """
    order = torch.arange(n, device=device).unsqueeze(0).expand(batch, n)
    if protected is not None:
        # Stable "unprotected first" ordering without relying on sort stability.
        key = protected.long() * n + order
        order = key.sort(dim=1).values[:, : n - k] % n
    return order[:, 1::2], order[:, 0::2]


def select_pairs(scores: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """Each source takes its best destination; the m sources with the best scores merge.

    scores: [B, ns, nd]. Returns (src_pick [B, m], dst_pick [B, m]) as positions in the
    source and destination lists.
    """
    best, best_dst = scores.max(dim=-1)
    src_pick = best.argsort(dim=-1, descending=True)[:, :m]
    return src_pick, best_dst.gather(1, src_pick)


@dataclass
class Merge:
    """One merge step over n tokens: ``src`` [B, m] tokens go into ``dst`` [B, m] tokens."""

    src: Tensor
    dst: Tensor
    keep: Tensor  # [B, n - m] surviving token indices, in their original order
    old_to_new: Tensor  # [B, n] new index of every old token (a source maps to its destination)

    def take(self, t: Tensor) -> Tensor:
        """Gather the surviving tokens of t: [B, n, ...] -> [B, n - m, ...]."""
        return _gather(t, self.keep)

    def add_into_dst(self, t: Tensor) -> Tensor:
        """t: [B, n, ...] with every source's value added to its destination (not yet reduced)."""
        idx = self.dst
        src_vals = _gather(t, self.src)
        if t.dim() == 3:
            idx = idx.unsqueeze(-1).expand(-1, -1, t.shape[-1])
        return t.scatter_add(1, idx, src_vals)

    def dst_mask(self, n: int) -> Tensor:
        """[B, n] True at destinations that received a source."""
        b = self.dst.shape[0]
        z = torch.zeros(b, n, device=self.dst.device)
        return z.scatter(1, self.dst, 1.0) > 0


def _gather(t: Tensor, idx: Tensor) -> Tensor:
    if t.dim() == 3:
        idx = idx.unsqueeze(-1).expand(-1, -1, t.shape[-1])
    return t.gather(1, idx)


def make_merge(src: Tensor, dst: Tensor, n: int) -> Merge:
    """Bookkeeping of a merge of token indices src -> dst among n tokens."""
    b, m = src.shape
    device = src.device
    arange = torch.arange(n, device=device).unsqueeze(0).expand(b, n)
    removed = torch.zeros(b, n, device=device, dtype=torch.long).scatter(1, src, 1)
    keep = (removed * n + arange).sort(dim=1).values[:, : n - m] % n
    old_to_new = torch.zeros(b, n, device=device, dtype=torch.long)
    new_idx = torch.arange(n - m, device=device).unsqueeze(0).expand(b, n - m)
    old_to_new = old_to_new.scatter(1, keep, new_idx)
    old_to_new = old_to_new.scatter(1, src, old_to_new.gather(1, dst))
    return Merge(src=src, dst=dst, keep=keep, old_to_new=old_to_new)


def weighted_mean(merge: Merge, x: Tensor, weight: Tensor) -> Tensor:
    """Each destination becomes the weighted mean of itself and its sources.

    x: [B, n, C], weight: [B, n] (ones: plain average, PAGTM Eq. 6; sizes: ToMe). -> [B, n - m, C]
    """
    num = merge.add_into_dst(x * weight.unsqueeze(-1))
    den = merge.add_into_dst(weight)
    return merge.take(num / den.unsqueeze(-1))


def mlerp(merge: Merge, x: Tensor, weight: Tensor) -> Tensor:
    """ToFu's norm-preserving merge: the weighted mean's direction, rescaled to the largest norm
    among the merged tokens. x: [B, n, C] -> [B, n - m, C]."""
    n = x.shape[1]
    mean = merge.add_into_dst(x * weight.unsqueeze(-1)) / merge.add_into_dst(weight).unsqueeze(-1)
    norms = x.norm(dim=-1)
    max_norm = norms.scatter_reduce(1, merge.dst, _gather(norms, merge.src), reduce="amax", include_self=True)
    rescaled = mean * (max_norm / mean.norm(dim=-1).clamp_min(1e-12)).unsqueeze(-1)
    out = torch.where(merge.dst_mask(n).unsqueeze(-1), rescaled, x)
    return merge.take(out)


def prune(merge: Merge, x: Tensor, weight: Tensor) -> Tensor:
    """ToFu's early layers: the sources are dropped, destinations unchanged."""
    return merge.take(x)


MergeFn = Callable[[Merge, Tensor, Tensor], Tensor]
