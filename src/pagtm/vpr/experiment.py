"""One experiment of ``pagtm eval``, ``table`` or ``ablate``: a dataset in one or both directions,
one :class:`~pagtm.vpr.evaluate.Evaluator` per direction, its results pooled, and the text and
files it reports.

>>> exp = open_experiment("gardens-point", setup=Setup(aggregators=["gem"]))
>>> rows = exp.run(lambda ev: [ev.run("pagtm", 0.5)])
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch.nn as nn

from .evaluate import BACKBONE, Evaluator, Result, Setup, evidence_markdown, markdown, paired_tests, pool
from .report import metadata, write_results

NOTE = ("R@N: share of queries (%) whose N nearest database images include a true match; bold: the best "
        "reduction method per column (with --equal-flops the smaller input, with --smaller-backbone that backbone, "
        "too); '(merges nothing)': the "
        "schedule removes no token at this size.")

EVIDENCE_NOTE = ("95% CI: percentile bootstrap (10,000 resamples) over queries, and for drift over images. drift: "
                 "1 - cosine between each image's descriptor and the unreduced model's, averaged; top-1 agr.: share "
                 "of queries whose top-1 database match is the unreduced model's (neither needs ground truth). "
                 "Paired tests, three families each corrected on its own (Holm-Bonferroni, significant: adjusted "
                 "p < 0.05): Recall@1, exact McNemar on per-query hits, every pair at the same r and each against "
                 "the baseline (a smaller backbone against every row); top-1 agreement, exact McNemar on per-query "
                 "agreement, and drift, Wilcoxon signed-rank on per-image drift, both between every pair of reduced "
                 "rows at any r.")


@dataclass
class Experiment:
    """``evaluators``: one per direction of the dataset (two with ``both_directions``);
    ``backbones``: the same for a smaller backbone (``open_experiment(smaller_backbone=...)``), or empty."""

    evaluators: list[Evaluator]
    backbones: list[Evaluator] = field(default_factory=list)
    backbone: str | None = None  # the smaller backbone's architecture

    @property
    def setup(self) -> Setup:
        return self.evaluators[0].setup

    @property
    def name(self) -> str:
        first = self.evaluators[0].dataset.name
        return first if len(self.evaluators) == 1 else f"{first} and reversed (queries pooled)"

    def run(self, fn: Callable[[Evaluator], list[Result]]) -> list[Result]:
        """``fn(evaluator)`` once per direction; two directions pooled query by query."""
        runs = [fn(ev) for ev in self.evaluators]
        return runs[0] if len(runs) == 1 else pool(runs[0], runs[1])

    def backbone_row(self) -> Result | None:
        """The smaller backbone, unreduced at the setup's input, as a row (``method`` BACKBONE; no
        drift: its descriptors live in another space), both directions pooled; None without one."""
        if not self.backbones:
            return None
        rows = [ev.run("none", 0.0, label=f"backbone {self.backbone}") for ev in self.backbones]
        for res in rows:
            res.method, res.backbone = BACKBONE, self.backbone
        return rows[0] if len(rows) == 1 else pool([rows[0]], [rows[1]])[0]

    def metadata(self, command: str, kind: str) -> dict:
        meta = metadata(self.evaluators, command, kind, self.name)
        if self.backbones:
            meta["smaller_backbone"] = self.backbones[0].setup.model_id
        return meta

    def report(self, results: Sequence[Result], groups: Sequence[tuple[str, Sequence[Result]]]) -> tuple[str, list[dict]]:
        """The printed text of a table or an ablation: one Recall table per ``(heading, rows)``
        group, the note, then the evidence with every paired test; and the tests."""
        aggs = self.setup.aggregators
        tests = paired_tests(list(results), aggs)
        tables = "\n\n".join(f"{heading}\n\n{markdown(list(rows), aggs)}" for heading, rows in groups)
        text = (f"{tables}\n\n{NOTE}\n\nEvidence\n\n{evidence_markdown(list(results), aggs, tests)}"
                f"\n\n{EVIDENCE_NOTE}")
        return text, tests

    def write(self, out: str | Path, stem: str, results: Sequence[Result], meta: dict, text: str) -> list[Path]:
        return write_results(out, stem, results, meta, text)


def open_experiment(data: str, model: nn.Module | None = None, setup: Setup | None = None, *, model_name: str = "dinov2_vits14",
                    reverse: bool = False, both_directions: bool = False, allow_unmatched: bool = False,
                    limit: int | None = None, smaller_backbone: str | None = None,
                    smaller_weights: str | None = None) -> Experiment:
    """``data``: a folder or a named dataset (``pagtm.vpr.download.resolve``: a local copy under
    ``$PAGTM_DATA`` or the cache, else downloaded). ``model``: loaded from ``model_name`` and
    ``setup.weights`` when None, cast to ``setup.dtype``'s weight dtype. Queries without a true
    match raise unless ``allow_unmatched`` (then they leave Recall, counted in the dataset's info).
    ``smaller_backbone``: an architecture (with ``smaller_weights``, default: embedded for ViT-S/14)
    run on the same images for :meth:`Experiment.backbone_row`."""
    from .. import models
    from .datasets import open_dataset
    from .download import resolve
    from .encode import weight_dtype

    if reverse and both_directions:
        raise ValueError("reverse and both_directions exclude each other")
    setup = setup or Setup()
    dataset = open_dataset(resolve(data))
    dataset = (dataset.reversed() if reverse else dataset).subset(limit)
    directions = [dataset, dataset.reversed()] if both_directions else [dataset]
    directions = [d.require_matches(allow_unmatched) for d in directions]
    if model is None:
        model = models.load(model_name, setup.weights, cache=setup.cache_dir is not None)
    model = model.to(weight_dtype(setup.dtype))
    backbones = []
    if smaller_backbone is not None:
        from .evaluate import model_id

        small = models.load(smaller_backbone, smaller_weights, cache=setup.cache_dir is not None)
        small = small.to(weight_dtype(setup.dtype))
        small_setup = replace(setup, model_id=model_id(smaller_backbone, smaller_weights), weights=smaller_weights)
        backbones = [Evaluator(small, d, small_setup) for d in directions]
    return Experiment([Evaluator(model, d, setup) for d in directions], backbones, smaller_backbone)
