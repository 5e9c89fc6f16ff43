"""Top-K pruning by attention (EViT's keep rule, Liang et al., ICLR 2022; used training-free as a
baseline by Haurum et al., ICCVW 2023), written from the papers: every block drops its m least
attended patch tokens, attention being what the CLS query pays each token (averaged over heads).
With ``fuse=True`` (EViT's inattentive-token fusion, off by default) the m + 1 least attended are
fused into one token, their attention-weighted mean, so a block still removes m.

Pruning discards features; for the token state (sizes, positions, ``unmerge``) a dropped token is
booked to its most similar kept token by key cosine, as ToFu's pruning layers book theirs."""

from __future__ import annotations

import torch
from torch import Tensor

from ..base import ReductionMethod
from ..config import Option
from ..matching import MergeFn, prune, weighted_mean
from ..registry import register
from ..state import TokenState


@register
class TopK(ReductionMethod):
    name = "topk"
    label = "Top-K"
    style = ("tab:orange", "v")
    order = 50
    defaults = {"size_weighted": False, "prop_attn": False}  # EViT has neither
    options = {
        "importance": Option("cls", "str", "attention a token receives: from the CLS query (EViT) or the mean "
                             "over all queries (PAGTM's importance)", choices=("cls", "mean")),
        "fuse": Option(False, "bool", "fuse the dropped tokens into one token (EViT) instead of discarding them"),
    }

    def needs_importance(self, layer: int) -> bool:
        return True

    @staticmethod
    def max_removals(n: int, protected: int) -> int:
        return max(n - 2, 0)  # keep at least one token, and one more for a fused token

    def candidates(self, layer: int, keys: Tensor, importance: Tensor | None, protected: Tensor | None,
                   k: int, m: int) -> tuple[Tensor, Tensor, dict]:
        order = importance.argsort(dim=1)  # least attended first
        if self.cfg.fuse:  # the m least attended fuse into the (m+1)-th: one token for m + 1
            return order[:, :m], order[:, m : m + 1], {}
        return order[:, :m], order[:, m:], {}

    def merge_fn(self, layer: int) -> MergeFn:
        return weighted_mean if self.cfg.fuse else prune

    def merge_weights(self, layer: int, state: TokenState, importance: Tensor | None) -> Tensor:
        # EViT fuses with the tokens' attention as weights; pruning ignores the weights.
        return importance.to(torch.promote_types(importance.dtype, torch.float32)) if self.cfg.fuse else state.size
