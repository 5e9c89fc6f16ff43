"""Aggregators: TokenSet -> global descriptor [B, D]. All accept merged tokens."""

from __future__ import annotations

from .boq import BoQ
from .pooling import CLS, GeM, MeanPool
from .salad import SALAD
from .vlad import VLAD, fit_vocabulary

TRAINING_FREE = ("cls", "mean", "gem", "vlad")
__all__ = ["BoQ", "CLS", "GeM", "MeanPool", "SALAD", "TRAINING_FREE", "VLAD", "build", "fit_vocabulary"]


def build(name: str, size_weighted: bool = False, vocabulary=None):
    """A training-free aggregator by name (``vlad`` needs its fitted ``vocabulary``)."""
    if name == "cls":
        return CLS()
    if name == "mean":
        return MeanPool(size_weighted)
    if name == "gem":
        return GeM(size_weighted=size_weighted)
    if name == "vlad":
        if vocabulary is None:
            raise ValueError("the VLAD aggregator needs a vocabulary (fit_vocabulary on database tokens)")
        return VLAD(vocabulary, size_weighted)
    raise ValueError(
        f"unknown aggregator {name!r}; training-free ones are {', '.join(TRAINING_FREE)} "
        "(SALAD and BoQ need their trained checkpoints: pagtm.vpr.aggregators.SALAD / BoQ)"
    )
