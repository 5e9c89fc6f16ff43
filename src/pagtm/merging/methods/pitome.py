"""PiToMe (Tran et al., NeurIPS 2024, "Accelerating Transformers with Spectrum-Preserving Token
Merging"), written from the paper: an energy score over the key-similarity graph marks tokens in
large clusters of similar tokens (high energy) as mergeable and keeps isolated ones; the 2m most
energetic tokens are split alternately in energy order into sources and destinations, and every
source merges into its most similar destination (ToMe's size-weighted average and proportional
attention). Keys only, so it runs with fused attention."""

from __future__ import annotations

import torch
from torch import Tensor

from ..attention import _exporting, map_batch_chunks
from ..base import ReductionMethod
from ..config import Option
from ..registry import register


# Images per chunk of the [b, n, n] similarity: about this many bytes, so each chunk's passes
# (threshold, expm1, select, sum) run in cache; ~1.5x faster than one pass over the batch.
ENERGY_CHUNK_BYTES = 2 << 20


def energy_scores(keys: Tensor, margin: float, alpha: float) -> Tensor:
    """E_i = 1/n sum_{j != i} f_m(cos(k_i, k_j)), f_m(x) = x if x >= m else alpha (exp(x - m) - 1).
    keys: [B, n, D] -> [B, n] float32 (or float64). Similarities above the margin count fully;
    below it they add a bounded negative amount, so a token with few close neighbours has low
    energy. Float32 even under bf16 autocast: on CPU it is faster there (no conversions in the
    elementwise passes) and the energy's ranking decides every merge."""
    dtype = torch.promote_types(keys.dtype, torch.float32)
    with torch.autocast(keys.device.type, enabled=False):
        k = keys.to(dtype)
        k = k / k.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        n = k.shape[1]

        def energy(kc: Tensor) -> Tensor:
            sim = kc @ kc.transpose(1, 2)  # [b, n, n]
            low = (sim - margin).expm1_()
            if alpha != 1:
                low.mul_(alpha)
            f = torch.where(sim >= margin, sim, low)
            return (f.sum(dim=-1) - f.diagonal(dim1=1, dim2=2)) / n  # no self-edges

        if _exporting():  # one batch-generic graph
            return energy(k)
        return map_batch_chunks(energy, n * n * k.element_size(), ENERGY_CHUNK_BYTES, k)


def energy_split(energy: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """The 2m most energetic tokens, alternately in descending energy: ranks 0, 2, 4, ... are the
    sources (each merges), ranks 1, 3, 5, ... the destinations. energy: [B, n] -> ([B, m], [B, m])."""
    order = energy.argsort(dim=1, descending=True)[:, : 2 * m]
    return order[:, 0::2], order[:, 1::2]


@register
class PiToMe(ReductionMethod):
    name = "pitome"
    label = "PiToMe"
    style = ("tab:purple", "D")
    order = 40
    defaults = {"size_weighted": True, "prop_attn": True}  # built on ToMe's merge and proportional attention
    options = {
        "margin": Option(0.9, "float", "margin m of block 1; m_l = margin (1 - l / L) with schedule 'linear'",
                         low=-1, high=1),
        "margin_schedule": Option("linear", "str", "'linear': the paper's m decreasing to 0 over the blocks; "
                                  "'constant': m in every block", choices=("linear", "constant")),
        "alpha": Option(1.0, "float", "scale of f_m below the margin", low=0),
    }

    def margin_at(self, layer: int) -> float:
        """Margin of block ``layer`` (0-based): the paper's 0.9 - 0.9 l / L with l the block index."""
        if self.cfg.margin_schedule == "constant":
            return self.cfg.margin
        return self.cfg.margin * (1 - layer / self.depth)

    def candidates(self, layer: int, keys: Tensor, importance: Tensor | None, protected: Tensor | None,
                   k: int, m: int) -> tuple[Tensor, Tensor, dict]:
        energy = energy_scores(keys, self.margin_at(layer), self.cfg.alpha)
        return (*energy_split(energy, m), {"energy": energy})  # the energy for figures: pagtm show draws it
