"""Aggregators: TokenSet -> global descriptor [B, D]. All accept merged tokens."""

from __future__ import annotations

from .boq import BoQ
from .pooling import CLS, GeM, MeanPool
from .salad import SALAD, salad_head_gmacs
from .vlad import VLAD, fit_vocabulary
from .vlad_buff import BurstVLAD, soft_counts
from .vlad_buff_trained import VLADBuFF

TRAINING_FREE = ("cls", "mean", "gem", "vlad", "vlad-buff")
NEEDS_VOCABULARY = ("vlad", "vlad-buff")
# Trained heads loaded from the checkpoint given as --weights (the backbone comes from the same file).
TRAINED = {"vlad-buff-trained": VLADBuFF}
__all__ = ["BoQ", "BurstVLAD", "CLS", "NEEDS_VOCABULARY", "GeM", "MeanPool", "SALAD", "salad_head_gmacs", "TRAINED", "TRAINING_FREE", "VLAD",
           "VLADBuFF", "build", "fit_vocabulary", "soft_counts"]


def build(name: str, size_weighted: bool = False, vocabulary=None, weights=None):
    """An aggregator by name: a training-free one (``vlad`` needs its fitted ``vocabulary``), or a
    trained head (``TRAINED``) from the checkpoint ``weights`` (it always counts token sizes)."""
    if name in TRAINED:
        if weights is None:
            raise ValueError(f"the {name} aggregator is a trained head: pass its checkpoint as weights (--weights "
                             "PATH, e.g. the official dnv2_NV_AB_wpca8192_last.ckpt, which also holds the backbone)")
        return TRAINED[name].from_checkpoint(weights)
    if name == "cls":
        return CLS()
    if name == "mean":
        return MeanPool(size_weighted)
    if name == "gem":
        return GeM(size_weighted=size_weighted)
    if name in NEEDS_VOCABULARY:
        if vocabulary is None:
            raise ValueError(f"the {name} aggregator needs a vocabulary (fit_vocabulary on database tokens)")
        return (VLAD if name == "vlad" else BurstVLAD)(vocabulary, size_weighted)
    raise ValueError(
        f"unknown aggregator {name!r}; training-free ones are {', '.join(TRAINING_FREE)}, trained ones (with "
        f"--weights) {', '.join(TRAINED)} (SALAD and BoQ: pagtm.vpr.aggregators.SALAD / BoQ in Python)"
    )
