"""Recall@N of backbone x token reduction x aggregator on a VPR dataset (Tables I and II)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from torch import nn

from .. import merging
from ..merging import MergeConfig
from ..models import embedded
from . import aggregators as aggs
from .datasets import VPRDataset
from .encode import DescriptorCache, encode_images, files_fingerprint
from .retrieval import RECALL_VALUES, evaluate_descriptors

ABLATION = {
    "feat": {"use_pos": False, "use_att_penalty": False, "use_protection": False},
    "feat+pos": {"use_att_penalty": False, "use_protection": False},
    "feat+pos+att": {"use_protection": False},
    "feat+pos+att+prot": {},
}


@dataclass
class Setup:
    """What stays fixed across the configurations of one table."""

    aggregators: list[str] = field(default_factory=lambda: ["cls", "gem", "vlad"])
    image_size: int = 322
    batch_size: int = 8
    vlad_clusters: int = 32
    size_weighted: bool = False
    model_id: str = "dinov2_vits14:embedded"
    cache_dir: Path | None = None
    vlad_max_tokens: int = 100_000


@dataclass
class Result:
    method: str
    r: float
    options: dict
    recalls: dict[str, dict[int, float]]
    seconds: float
    label: str = ""

    def row(self) -> dict:
        out = {"label": self.label or self.method, "method": self.method, "r": self.r, "options": self.options, "seconds": round(self.seconds, 2)}
        for agg, rec in self.recalls.items():
            for n, v in rec.items():
                out[f"{agg}_R@{n}"] = round(v, 2)
        return out


class Evaluator:
    """Runs configurations on one dataset and model, sharing the VLAD vocabulary and caches."""

    def __init__(self, model: nn.Module, dataset: VPRDataset, setup: Setup):
        self.model, self.dataset, self.setup = model, dataset, setup
        self.cache = DescriptorCache(setup.cache_dir / "descriptors" if setup.cache_dir else None)
        self.fingerprint = files_fingerprint(dataset.database + dataset.queries)
        self._vocab: np.ndarray | None = None
        for name in setup.aggregators:
            aggs.build(name, vocabulary=np.zeros((1, 1)))  # fail early on an unknown name

    # -- VLAD vocabulary: database patch tokens of the unreduced model ---------------------
    def vocabulary(self) -> np.ndarray:
        if self._vocab is not None:
            return self._vocab
        key = self.cache.key(kind="vlad_vocab", model=self.setup.model_id, size=self.setup.image_size,
                             k=self.setup.vlad_clusters, files=files_fingerprint(self.dataset.database))
        vocab = self.cache.get(key)
        if vocab is None:
            collected: list[np.ndarray] = []
            rng = np.random.default_rng(0)
            per_batch = max(1, self.setup.vlad_max_tokens * self.setup.batch_size // max(1, len(self.dataset.database)))

            def take(tokens):
                t = tokens.patches.reshape(-1, tokens.patches.shape[-1]).float().numpy()
                collected.append(t[rng.choice(len(t), min(len(t), per_batch), replace=False)])

            merging.remove(self.model)
            encode_images(self.model, self.dataset.database, {}, self.setup.image_size, self.setup.batch_size,
                          desc="VLAD vocabulary (database, unreduced)", on_tokens=take)
            vocab = aggs.fit_vocabulary(np.concatenate(collected), self.setup.vlad_clusters)
            self.cache.put(key, vocab)
        self._vocab = vocab
        return vocab

    def _aggregators(self) -> dict[str, nn.Module]:
        vocab = self.vocabulary() if "vlad" in self.setup.aggregators else None
        return {a: aggs.build(a, self.setup.size_weighted, vocab) for a in self.setup.aggregators}

    def run(self, method: str, r: float, label: str = "", **options) -> Result:
        """One configuration: ``method`` "none" is the unreduced model."""
        if method == "none":
            cfg_dict: dict = {}
        else:
            cfg = MergeConfig.from_options(method, r, **options)
            cfg_dict = asdict(cfg)
        aggregators = self._aggregators()
        vocab_id = None if self._vocab is None else float(np.abs(self._vocab).sum())
        keys = {
            name: self.cache.key(kind="desc", model=self.setup.model_id, size=self.setup.image_size, method=method,
                                 cfg=cfg_dict, agg=name, size_weighted=self.setup.size_weighted,
                                 vocab=vocab_id if name == "vlad" else None, files=self.fingerprint)
            for name in aggregators
        }
        start = time.perf_counter()
        cached = {name: self.cache.get(k) for name, k in keys.items()}
        if any(v is None for v in cached.values()):
            if method == "none":
                merging.remove(self.model)
            else:
                merging.apply_config(self.model, cfg)
            try:
                paths = self.dataset.database + self.dataset.queries
                desc = encode_images(self.model, paths, aggregators, self.setup.image_size, self.setup.batch_size,
                                     desc=f"{label or method} r={r}")
            finally:
                merging.remove(self.model)
            for name, k in keys.items():
                self.cache.put(k, desc[name])
                cached[name] = desc[name]
        n_db = len(self.dataset.database)
        recalls = {
            name: evaluate_descriptors(d[:n_db], d[n_db:], self.dataset.positives, RECALL_VALUES)
            for name, d in cached.items()
        }
        return Result(method, r if method != "none" else 0.0, options, recalls, time.perf_counter() - start, label)


def table(evaluator: Evaluator, methods: list[str], rs: list[float]) -> list[Result]:
    """Table I: the unreduced baseline once, then every method at every r."""
    results = []
    if "none" in methods:
        results.append(evaluator.run("none", 0.0, label="baseline"))
    for r in rs:
        for m in methods:
            if m != "none":
                results.append(evaluator.run(m, r))
    return results


def ablation(evaluator: Evaluator, r: float) -> list[Result]:
    """Table II: PAGTM's four configurations, each adding one component."""
    return [evaluator.run("pagtm", r, label=label, **opts) for label, opts in ABLATION.items()]


def markdown(results: list[Result], aggregators: list[str], ns=(1, 5)) -> str:
    """A Markdown table shaped like the paper's Table I (R@1 / R@5 per aggregator)."""
    head = "| Method | r | " + " | ".join(f"{a.upper()} R@{n}" for a in aggregators for n in ns) + " |"
    sep = "|---|---|" + "---|" * (len(aggregators) * len(ns))
    lines = [head, sep]
    best = {(a, n): max(res.recalls[a][n] for res in results if res.method != "none") for a in aggregators for n in ns
            if any(res.method != "none" for res in results)}
    for res in results:
        cells = []
        for a in aggregators:
            for n in ns:
                v = res.recalls[a][n]
                bold = res.method != "none" and abs(v - best.get((a, n), -1)) < 1e-9
                cells.append(f"**{v:.2f}**" if bold else f"{v:.2f}")
        lines.append(f"| {res.label or res.method} | {res.r:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def model_id(name: str, weights: str | None) -> str:
    """Identity of the weights for cache keys."""
    if weights is None:
        return f"{name}:embedded:{embedded.CONVERTER_VERSION}"
    p = Path(weights)
    if p.is_file():
        st = p.stat()
        return f"{name}:{p.resolve()}:{st.st_size}:{int(st.st_mtime)}"
    return f"{name}:{weights}"


__all__ = ["ABLATION", "Evaluator", "Result", "Setup", "ablation", "markdown", "model_id", "table"]
