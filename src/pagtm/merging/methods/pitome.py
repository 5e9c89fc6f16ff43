"""PiToMe (Tran et al., NeurIPS 2024, "Accelerating Transformers with Spectrum-Preserving Token
Merging"), as the authors' code runs it (hchautran/PiToMe at 550b5dee, read, not copied): an
energy score over the key-similarity graph marks tokens in large clusters of similar tokens
(high energy) as mergeable and keeps isolated ones. In the first half of the blocks all tokens
are split alternately in energy order and the m sources with the best edges merge (ToMe's
matching); later blocks split the 2m most energetic tokens and every source merges into its most
similar destination. ToMe's size-weighted average. The paper's readings are options (``energy``,
``bsm_fraction``, ``margin``, ``prop_attn``). Keys only, so it runs with fused attention."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ...kernels.policy import exporting
from ..attention import map_batch_chunks
from ..base import ReductionMethod, unit_keys
from ..config import Option
from ..registry import register


# Images per chunk of the [b, n, n] similarity: about this many bytes, so each chunk's passes
# (threshold, expm1, select, sum) run in cache; ~1.5x faster than one pass over the batch.
ENERGY_CHUNK_BYTES = 2 << 20


def energy_scores(keys: Tensor, margin: float, alpha: float, form: str = "code") -> Tensor:
    """Energy of every token over the key-cosine graph. keys: [B, n, D] -> [B, n] float32 (or float64).

    form "code" (the authors' code, hchautran/PiToMe ``pitome_vision``): E_i = 1/n sum_j
    elu(cos_ij - m, alpha) over all j, the token itself included, i.e. the excess over the
    margin above it and alpha (exp(cos - m) - 1) below. form "paper" (Sec. 3's equation as
    written): E_i = 1/n sum_{j != i} f_m(cos_ij), f_m(x) = x above the margin. Either way a token
    with few close neighbours has low energy. Float32 even under bf16 autocast: on CPU it is
    faster there (no conversions in the elementwise passes) and the ranking decides every merge."""
    with torch.autocast(keys.device.type, enabled=False):
        k = unit_keys(keys)
        n = k.shape[1]

        def energy(kc: Tensor) -> Tensor:
            sim = kc @ kc.transpose(1, 2)  # [b, n, n]
            if form == "code":
                return torch.nn.functional.elu(sim.sub_(margin), alpha).sum(dim=-1) / n
            low = (sim - margin).expm1_()
            if alpha != 1:
                low.mul_(alpha)
            f = torch.where(sim >= margin, sim, low)
            return (f.sum(dim=-1) - f.diagonal(dim1=1, dim2=2)) / n  # no self-edges

        if exporting():  # one batch-generic graph
            return energy(k)
        return map_batch_chunks(energy, n * n * k.element_size(), ENERGY_CHUNK_BYTES, k)


def energy_split(energy: Tensor, m: int | None) -> tuple[Tensor, Tensor]:
    """The 2m most energetic tokens (m None: all of them), alternately in descending energy:
    ranks 0, 2, 4, ... are the sources, ranks 1, 3, 5, ... the destinations.
    energy: [B, n] -> (src [B, m or ceil(n / 2)], dst [B, m or floor(n / 2)])."""
    order = energy.argsort(dim=1, descending=True)
    if m is not None:
        order = order[:, : 2 * m]
    return order[:, 0::2], order[:, 1::2]


@register
class PiToMe(ReductionMethod):
    name = "pitome"
    label = "PiToMe"
    style = ("tab:purple", "D")
    order = 40
    # The authors' code (commit 550b5dee): ToMe's size-weighted merge; its ViT patch never passes
    # the sizes to the attention, so no proportional attention.
    defaults = {"size_weighted": True, "prop_attn": False}
    options = {
        "margin": Option(0.75, "float", "margin m of block 1; m_l = margin (1 - l / L) with schedule 'linear' "
                         "(the code's 0.75; the paper's 0.9)", low=-1, high=1),
        "margin_schedule": Option("linear", "str", "'linear': m decreasing to 0 over the blocks; "
                                  "'constant': m in every block", choices=("linear", "constant")),
        "alpha": Option(1.0, "float", "scale of the energy below the margin", low=0),
        "energy": Option("code", "str", "'code': mean of elu(cos - m) over all tokens (the authors' code); "
                         "'paper': mean of cos above m over the other tokens (the paper's equation)",
                         choices=("code", "paper")),
        "bsm_fraction": Option(0.5, "float", "the first ceil(fraction L) blocks split all tokens by energy and "
                               "merge ToMe's best edges (the code's 0.5); the others, and all blocks with 0 "
                               "(the paper), merge the 2m most energetic", low=0, high=1),
    }
    # The paper's text where the code reads otherwise (docs/methods.md), for ``ablate --readings``.
    readings = {
        "energy=paper": {"energy": "paper"},
        "top-2m in every block": {"bsm_fraction": 0.0},
        "paper (energy, top-2m, margin 0.9, prop. attention)": {"energy": "paper", "bsm_fraction": 0.0,
                                                                "margin": 0.9, "prop_attn": True},
    }

    def margin_at(self, layer: int) -> float:
        """Margin of block ``layer`` (0-based): margin (1 - l / L) with l the block index."""
        if self.cfg.margin_schedule == "constant":
            return self.cfg.margin
        return self.cfg.margin * (1 - layer / self.depth)

    def matches_all(self, layer: int) -> bool:
        """Whether block ``layer`` (0-based) splits all tokens in energy order (the code's early blocks)."""
        return layer < math.ceil(self.cfg.bsm_fraction * self.depth - 1e-9)

    def candidates(self, layer: int, keys: Tensor, importance: Tensor | None, protected: Tensor | None,
                   k: int, m: int) -> tuple[Tensor, Tensor, dict]:
        """Early blocks: every token, alternately in energy order (the default selection then
        merges the m sources with the best edges, as ToMe's); later blocks: the 2m most
        energetic, so every source merges into its most similar destination."""
        energy = energy_scores(keys, self.margin_at(layer), self.cfg.alpha, self.cfg.energy)
        split = energy_split(energy, None if self.matches_all(layer) else m)
        return (*split, {"energy": energy})  # the energy for figures: pagtm show draws it
