"""PAGTM (the paper, Section III, Algorithm 1): key similarity + 2D positional proximity
+ attention-aware penalty, attention-based protection from layer 3 on, plain-average merge."""

from __future__ import annotations

from torch import Tensor

from .base import ReductionMethod, cosine_scores, gather_tokens
from .state import TokenState


def positional_proximity(coords: Tensor, src: Tensor, dst: Tensor, eps: float) -> Tensor:
    """Eq. 3: S_pos = 1 - (d - d_min) / (d_max - d_min + eps), d the grid distance of every
    (source, destination) pair, d_min/d_max over this layer's pairs of each image.
    coords: [B, n, 2] -> [B, ns, nd]."""
    d = (gather_tokens(coords, src).unsqueeze(2) - gather_tokens(coords, dst).unsqueeze(1)).pow(2).sum(-1).sqrt()
    d_min = d.amin(dim=(1, 2), keepdim=True)
    d_max = d.amax(dim=(1, 2), keepdim=True)
    return 1 - (d - d_min) / (d_max - d_min + eps)


def attention_penalty(importance: Tensor, src: Tensor, dst: Tensor, eps: float) -> Tensor:
    """Eq. 4: S_att = 1 - ((I_i + I_j) / 2 - I_min) / (I_max - I_min + eps), I_min/I_max over
    the patch tokens of this layer. importance: [B, n] -> [B, ns, nd]."""
    i_min = importance.amin(dim=1, keepdim=True).unsqueeze(-1)
    i_max = importance.amax(dim=1, keepdim=True).unsqueeze(-1)
    pair = (importance.gather(1, src).unsqueeze(2) + importance.gather(1, dst).unsqueeze(1)) / 2
    return 1 - (pair - i_min) / (i_max - i_min + eps)


class PAGTM(ReductionMethod):
    name = "pagtm"

    def _attention_active(self, layer: int) -> bool:
        return layer + 1 >= self.cfg.attention_from_layer

    def needs_importance(self, layer: int) -> bool:
        cfg = self.cfg
        return self._attention_active(layer) and (cfg.use_protection or cfg.use_att_penalty)

    def scores(self, layer: int, keys: Tensor, importance: Tensor | None, state: TokenState,
               src: Tensor, dst: Tensor) -> Tensor:
        """Eq. 5: S = lf S_feat + lp S_pos (+ la S_att from layer 3 on); disabled terms drop out."""
        cfg = self.cfg
        score = 0.0
        if cfg.use_feat:
            score = cfg.lambda_feat * cosine_scores(keys, src, dst)
        if cfg.use_pos:
            score = score + cfg.lambda_pos * positional_proximity(state.coords(), src, dst, cfg.eps)
        if cfg.use_att_penalty and self._attention_active(layer):
            score = score + cfg.lambda_att * attention_penalty(importance, src, dst, cfg.eps)
        if isinstance(score, float):
            raise ValueError("PAGTM needs at least one of use_feat, use_pos, use_att_penalty")
        return score
