"""Quality of a candidate: Recall@1 where the images have ground truth, else label-free top-1
agreement with the unreduced model (leave-one-out retrieval).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from torch import nn

from ... import merging
from ...errors import InputError
from .space import Candidate


def self_retrieval_top1(desc: np.ndarray) -> np.ndarray:
    """Leave-one-out retrieval over one image set: every image's most similar other image.
    desc: [n, D] (cosine similarity) -> [n] indices."""
    desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    return sim.argmax(axis=1)


def self_retrieval_agreement(reference: np.ndarray, desc: np.ndarray) -> tuple[float, tuple[float, float]]:
    """Label-free quality (%): the share of images whose most similar other image (leave-one-out
    over the user's own images) is the one the unreduced model at full size retrieves, with a 95%
    bootstrap interval. It promises that a configuration retrieves what the full model would; it
    says nothing of whether the full model itself retrieves the right place."""
    return _agreement_score(self_retrieval_top1(reference) == self_retrieval_top1(desc))


def _agreement_score(hits: np.ndarray) -> tuple[float, tuple[float, float]]:
    """(agreement %, its 95% bootstrap interval) of per-image agreement hits: bool [N]."""
    from ..stats import bootstrap_ci

    return 100 * float(np.mean(hits)), bootstrap_ci(hits)


# -- quality on the user's images ----------------------------------------------------------

def recall_quality(model: nn.Module, dataset, setup, aggregator: str = "gem"):
    """``quality`` for :func:`tune` on a VPR dataset with ground truth: Recall@1 (%) of
    ``aggregator`` with its bootstrap interval, and the descriptors' drift from the unreduced model
    at the setup's size. One :class:`~pagtm.vpr.Evaluator` per (input side, precision), sharing
    pagtm's descriptor cache (a rerun evaluates nothing twice)."""
    from ..evaluate import Evaluator
    from ..stats import descriptor_drift

    evaluators: dict[tuple[int, str], Evaluator] = {}

    def evaluator(size: int, precision: str) -> Evaluator:
        key = (size, precision)
        if key not in evaluators:
            evaluators[key] = Evaluator(model, dataset, replace(setup, image_size=size, dtype=precision,
                                                                aggregators=[aggregator]))
        return evaluators[key]

    def quality(c: Candidate):
        ev = evaluator(c.size, c.precision)
        label = f"{c.method} @{c.size}px"  # the evaluator adds r
        desc, removed = ev.descriptors(c.method, c.r, label, **dict(c.options))
        res = ev.score(c.method, c.r, desc, removed, label, **dict(c.options))
        ref, _ = evaluator(setup.image_size, "fp32").descriptors("none", 0.0, "baseline")  # kept by that evaluator
        drift = descriptor_drift(ref[aggregator], desc[aggregator])
        return res.recalls[aggregator][1], res.ci95[aggregator][1], drift, res.hits[aggregator][1]

    return quality


def agreement_quality(model: nn.Module, images: Sequence[Path], size: int, batch_size: int = 8,
                      aggregator: str = "gem", kernels=None):
    """``quality`` for :func:`tune` on a folder of the user's own images without ground truth:
    :func:`self_retrieval_agreement` with the unreduced model at ``size``, and the drift."""
    from .. import aggregators as aggs
    from ..encode import DTYPES, encode_images
    from ..stats import descriptor_drift

    if aggregator in aggs.NEEDS_VOCABULARY or aggregator in aggs.TRAINED:
        raise InputError(f"--agg {aggregator}: label-free tuning takes an aggregator without a fitted vocabulary or "
                         "checkpoint (cls or gem)")
    if len(images) < 3:
        raise InputError(f"--images: {len(images)} image(s); label-free tuning needs at least 3 (each is a query "
                         "against the others)")
    head = {aggregator: aggs.build(aggregator)}
    cache: dict[Candidate, np.ndarray] = {}

    def describe(c: Candidate) -> np.ndarray:
        if c not in cache:
            with merging.patched(model, c.method, c.r, kernels=kernels, **dict(c.options)):
                cache[c] = encode_images(model, images, head, c.size, batch_size, desc=c.label,
                                         autocast_dtype=DTYPES[c.precision])[aggregator]
        return cache[c]

    reference = Candidate("none", 0.0, size, "fp32")

    ref_top1: np.ndarray | None = None  # the reference's leave-one-out matches, found once

    def quality(c: Candidate):
        nonlocal ref_top1
        ref, desc = describe(reference), describe(c)
        if ref_top1 is None:
            ref_top1 = self_retrieval_top1(ref)
        hits = ref_top1 == self_retrieval_top1(desc)  # what self_retrieval_agreement scores
        value, ci = _agreement_score(hits)
        return value, ci, descriptor_drift(ref, desc), hits

    return quality
