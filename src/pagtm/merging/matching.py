"""The matching skeleton shared by ToMe, ToFu and PAGTM (bipartite, as in ToMe's merge.py).

Pure functions on tensors. The caller supplies which tokens may merge and a score for every
(source, destination) pair; this module picks the pairs and returns a ``Merge`` whose methods
and the merge functions below apply it to any per-token tensor. Only gather/scatter_add/sort are used (no scatter_reduce 'mean'),
so the merge exports to ONNX.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..kernels.policy import exporting


def unmasked_in_order(mask: Tensor, count: int) -> Tensor:
    """Indices of the ``count`` unmasked entries of every row, in their original order.

    mask: [B, n] bool (the same number of True in every row) -> [B, count]. One integer sort
    of ``mask * n + index``, so it does not rely on sort stability and exports to ONNX.
    """
    return ranked_in_order(mask.long(), count)


def ranked_in_order(rank: Tensor, count: int) -> Tensor:
    """Indices of every row sorted by ``rank`` (ties: current order), the first ``count`` of them.

    rank: [B, n] small non-negative integers -> [B, count]. One integer sort of ``rank * n + index``.
    """
    n = rank.shape[1]
    order = torch.arange(n, device=rank.device).unsqueeze(0)
    return (rank * n + order).sort(dim=1).values[:, :count] % n


def split_candidates(
    n: int, batch: int, device, protected: Tensor | None = None, k: int = 0
) -> tuple[Tensor, Tensor]:
    """Alternate the mergeable tokens, in their current order, into destinations and sources.

    protected: [B, n] bool marking the k tokens (same k in every image) kept out of both sets.
    Returns (src_idx [B, ns], dst_idx [B, nd]) token indices; the even-ranked candidates are
    destinations and the odd-ranked ones sources, as ToMe's split falls for a CLS-only ViT
    (CLS sits at index 0 of ToMe's source set, so patch 0 is a destination).
    """
    if protected is None:
        order = torch.arange(n, device=device).unsqueeze(0).expand(batch, n)
    else:
        order = unmasked_in_order(protected, n - k)
    return order[:, 1::2], order[:, 0::2]


def select_pairs(scores: Tensor, m: int, src_bias: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Each source takes its best destination; the m sources with the best scores merge.

    scores: [B, ns, nd]; src_bias: [B, ns] added to every score of a source (it cannot change
    the source's best destination, so it is added after the max). Returns (src_pick [B, m],
    dst_pick [B, m]) as positions in the source and destination lists.

    The best score of every source is a plain ``amax`` (on the CPU much faster than ``max`` with
    indices); the best destination is looked up for the m chosen sources only, with ``max`` on
    their rows, so ties resolve exactly as a full ``scores.max(dim=-1)`` would.
    """
    best = scores.amax(dim=-1)
    if src_bias is not None:
        best = best + src_bias
    src_pick = best.argsort(dim=-1, descending=True)[:, :m]
    rows = scores.gather(1, src_pick.unsqueeze(-1).expand(-1, -1, scores.shape[-1]))  # [B, m, nd]
    return src_pick, rows.max(dim=-1).indices


@dataclass
class Merge:
    """One merge step: patch tokens ``src`` [B, m] go into patch tokens ``dst`` [B, m].

    Indices count patch tokens only; the ``prefix`` CLS/register tokens in front of them are
    always kept. Merging touches the m destination rows only, so a step costs one gather of
    the tokens plus O(m C) work, not several passes over all tokens.
    """

    src: Tensor
    dst: Tensor
    keep: Tensor  # [B, n - m] surviving patch indices, in their new order (see make_merge)
    old_to_new: Tensor  # [B, n] new index of every old patch token (a source maps to its destination)
    prefix: int = 0

    @property
    def new_dst(self) -> Tensor:
        """[B, m] index of each source's destination among the surviving patch tokens."""
        return self.old_to_new.gather(1, self.dst)

    def take(self, t: Tensor) -> Tensor:
        """Surviving entries of a per-patch tensor t: [B, n, ...] -> [B, n - m, ...]."""
        return batched_take(t, self.keep)

    def take_tokens(self, x: Tensor) -> Tensor:
        """Surviving tokens of x: [B, prefix + n, C] -> [B, prefix + n - m, C]."""
        if self.prefix == 0:
            return batched_take(x, self.keep)
        b = x.shape[0]
        head = torch.arange(self.prefix, device=x.device).unsqueeze(0).expand(b, self.prefix)
        return batched_take(x, torch.cat([head, self.keep + self.prefix], dim=1))

    def sum_into_dst(self, t: Tensor) -> Tensor:
        """Per-patch t: [B, n] with every source's value added to its destination, survivors only."""
        return self.take(t.scatter_add(1, self.dst, t.gather(1, self.src)))


def batched_take(t: Tensor, idx: Tensor) -> Tensor:
    """Rows of every image: t [B, n, ...], idx [B, k] -> [B, k, ...].

    Same as ``t.gather(1, idx[..., None].expand(...))`` but as one ``index_select`` of whole
    rows on the flattened batch, about 3x faster on CPU than gather with an expanded index.
    """
    b, n = t.shape[0], t.shape[1]
    if b == 1 and not exporting():  # one frame: no batch offsets to add (4 ops fewer per call)
        return t[0].index_select(0, idx[0]).unsqueeze(0)
    flat = (idx + torch.arange(b, device=idx.device).unsqueeze(1) * n).reshape(-1)
    return t.reshape(b * n, *t.shape[2:]).index_select(0, flat).reshape(b, idx.shape[1], *t.shape[2:])


def make_merge(src: Tensor, dst: Tensor, n: int, prefix: int = 0, dst_set: Tensor | None = None) -> Merge:
    """Bookkeeping of a merge of patch indices src -> dst [B, m] among n patch tokens.

    The survivors keep their current order, or with ``dst_set`` ([B, nd], every destination
    candidate of the split) the order ToMe's code leaves them in: the tokens outside that set
    first, then the set, each in current order (ToMe returns ``cat([unmerged sources, dst])``).
    """
    b, m = src.shape
    device = src.device
    rank = torch.zeros(b, n, device=device, dtype=torch.long)
    if dst_set is not None:
        rank = rank.scatter(1, dst_set, 1)
    keep = ranked_in_order(rank.scatter(1, src, 2), n - m)  # the merged sources sort last and drop
    old_to_new = torch.zeros(b, n, device=device, dtype=torch.long)
    new_idx = torch.arange(n - m, device=device).unsqueeze(0).expand(b, n - m)
    old_to_new = old_to_new.scatter(1, keep, new_idx)
    old_to_new = old_to_new.scatter(1, src, old_to_new.gather(1, dst))
    return Merge(src=src, dst=dst, keep=keep, old_to_new=old_to_new, prefix=prefix)


def _src_dst_rows(merge: Merge, x: Tensor) -> tuple[Tensor, Tensor]:
    p = merge.prefix
    return batched_take(x, merge.src + p), batched_take(x, merge.dst + p)


def weighted_mean(merge: Merge, x: Tensor, weight: Tensor) -> Tensor:
    """Each destination becomes the weighted mean of itself and its sources.

    x: [B, P + n, C]; weight: [B, n] (ones: plain average, PAGTM Eq. 6; sizes: ToMe).
    -> [B, P + n - m, C]. Written as x_d + sum_s w_s (x_s - x_d) / W_d, W_d the group's total
    weight, which equals (w_d x_d + sum_s w_s x_s) / W_d and only touches destination rows.
    """
    out = merge.take_tokens(x)
    xs, xd = _src_dst_rows(merge, x)
    ws = weight.gather(1, merge.src)
    group = weight.scatter_add(1, merge.dst, ws).gather(1, merge.dst)  # W_d seen from each source
    delta = (xs - xd) * (ws / group).unsqueeze(-1).to(x.dtype)  # sizes stay float32, x may be bf16
    idx = (merge.new_dst + merge.prefix).unsqueeze(-1).expand_as(delta)
    return out.scatter_add_(1, idx, delta)  # out is a fresh gather: in place


def mlerp(merge: Merge, x: Tensor, weight: Tensor) -> Tensor:
    """ToFu's norm-preserving merge: the weighted mean's direction, rescaled to the largest norm
    among the merged tokens. x: [B, P + n, C] -> [B, P + n - m, C]."""
    out = weighted_mean(merge, x, weight)
    xs, xd = _src_dst_rows(merge, x)
    pair_max = torch.maximum(xs.norm(dim=-1), xd.norm(dim=-1))  # [B, m]
    new_dst = merge.new_dst
    zeros = torch.zeros(out.shape[0], out.shape[1] - merge.prefix, device=x.device, dtype=x.dtype)
    group_max = zeros.scatter_reduce(1, new_dst, pair_max, reduce="amax", include_self=True).gather(1, new_dst)
    idx = (new_dst + merge.prefix).unsqueeze(-1).expand_as(xs)
    rows = out.gather(1, idx)  # the group means, once per source (duplicates are identical)
    rows = rows * (group_max / rows.norm(dim=-1).clamp_min(1e-12)).unsqueeze(-1)
    return out.scatter_(1, idx, rows)


def prune(merge: Merge, x: Tensor, weight: Tensor) -> Tensor:
    """ToFu's early layers: the sources are dropped, destinations unchanged."""
    return merge.take_tokens(x)


MergeFn = Callable[[Merge, Tensor, Tensor], Tensor]
