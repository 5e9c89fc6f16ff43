"""Recall@N of backbone x token reduction x aggregator on a VPR dataset (Tables I and II)."""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .. import merging
# the equal-compute rows: the unreduced model at a smaller input, and a smaller backbone unreduced
from ..bench.flops import equal_flops_size  # noqa: F401  (re-exported)
from ..bench.throughput import BACKBONE, RESIZE
from ..kernels.policy import KernelPolicy, resolve as resolve_kernels
from ..merging import MergeConfig
from ..merging.patch import uses_kernels
from ..merging.hosts import find_host
from ..errors import InputError
from ..models import embedded
from ..models.images import check_images
from . import aggregators as aggs
from .datasets import VPRDataset
from .cache import DescriptorCache, array_digest, combine, file_digest
from .encode import DTYPES, WEIGHT_DTYPES, encode_images, weight_dtype
from .retrieval import RECALL_VALUES, recall_at_n, search
from .stats import (ALPHA, agreement_hits, bootstrap_ci, bootstrap_mean_ci, hits_at_n, holm, image_drift, mcnemar_exact,
                    wilcoxon_signed_rank)

# One attention rule for all methods (Table I in both settings): the published defaults differ.
ATTENTION_RULES = {"published": {}, "on": {"prop_attn": True, "size_weighted": True},
                   "off": {"prop_attn": False, "size_weighted": False}}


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
    dtype: str = "fp32"  # backbone precision: "fp32", "bf16"/"fp16" under torch.autocast, "bf16-weights" cast
    index: Any = None  # pagtm.vpr.index.IndexKnobs of an approximate faiss index; None: exact search
    nprobe: int | None = None
    compile: bool = False  # every backbone pass through torch.compile (the deployed runtime), graphs per configuration
    kernels: Any = None  # pagtm.kernels.resolve's request ("auto", "torch", a path, a dict); None: $PAGTM_KERNELS or auto
    weights: str | None = None  # the checkpoint the trained aggregators (aggregators.TRAINED) load their head from


class NothingMergedWarning(UserWarning):
    """A configuration whose schedule removes no token at the given input size."""


@dataclass
class Result:
    """One row of a table. ``method`` "none" is the unreduced model, ``RESIZE`` the unreduced model
    at the smaller input of equal FLOPs to its ``r`` (``image_size``), ``BACKBONE`` a smaller DINOv2
    (``backbone``) unreduced at the full input."""

    method: str
    r: float
    options: dict
    recalls: dict[str, dict[int, float]]
    seconds: float
    label: str = ""
    tokens_removed: int = 0  # patch tokens the schedule removes over all blocks
    num_patches: int = 0
    ci95: dict[str, dict[int, tuple[float, float]]] = field(default_factory=dict)  # bootstrap over queries
    hits: dict[str, dict[int, np.ndarray]] = field(default_factory=dict, repr=False)  # per-query, for paired tests
    top1: dict[str, np.ndarray] = field(default_factory=dict, repr=False)  # top-1 database index per query
    drift: dict[str, float] = field(default_factory=dict)  # mean 1 - cos to the unreduced descriptors
    top1_agreement: dict[str, float] = field(default_factory=dict)  # share of queries with the same top-1
    drift_images: dict[str, np.ndarray] = field(default_factory=dict, repr=False)  # per image, for paired tests
    agreement: dict[str, np.ndarray] = field(default_factory=dict, repr=False)  # per query: the same top-1
    fidelity_ci95: dict[str, dict[str, tuple[float, float]]] = field(default_factory=dict)  # agg -> drift, agreement
    image_size: int | None = None  # the input side of this row where it is not the setup's
    timing: dict[int, dict[str, float]] = field(default_factory=dict)  # batch -> ms per image, paired speed-up
    backbone: str | None = None  # the architecture of a BACKBONE row

    def set_fidelity(self, agg: str) -> None:
        """The means and 95% bootstrap intervals of ``agg``'s per-image drift and per-query agreement."""
        self.drift[agg] = float(self.drift_images[agg].mean())
        self.top1_agreement[agg] = float(self.agreement[agg].mean())
        self.fidelity_ci95[agg] = {"drift": bootstrap_mean_ci(self.drift_images[agg]),
                                   "agreement": bootstrap_ci(self.agreement[agg])}

    @property
    def merges_nothing(self) -> bool:
        """A reduction row whose schedule removed no token (r too small for the input size)."""
        return self.method not in ("none", RESIZE, BACKBONE) and self.tokens_removed == 0 and self.r > 0

    def row(self) -> dict:
        out = {"label": self.label or self.method, "method": self.method, "r": self.r, "options": self.options,
               "tokens_removed": self.tokens_removed, "num_patches": self.num_patches,
               "merges_nothing": self.merges_nothing, "seconds": round(self.seconds, 2)}
        if self.image_size is not None:
            out["image_size"] = self.image_size
        if self.backbone is not None:
            out["backbone"] = self.backbone
        for agg, rec in self.recalls.items():
            for n, v in rec.items():
                out[f"{agg}_R@{n}"] = round(v, 2)
                if agg in self.ci95:
                    out[f"{agg}_R@{n}_ci95"] = [round(x, 2) for x in self.ci95[agg][n]]
        for batch, t in sorted(self.timing.items()):
            out[f"ms_b{batch}"], out[f"speedup_b{batch}"] = round(t["ms"], 2), round(t["speedup"], 3)
        if self.drift:
            out["drift"] = {a: round(v, 6) for a, v in self.drift.items()}
            out["top1_agreement"] = {a: round(v, 4) for a, v in self.top1_agreement.items()}
            if self.fidelity_ci95:
                out["drift_ci95"] = {a: [round(x, 6) for x in ci["drift"]] for a, ci in self.fidelity_ci95.items()}
                out["top1_agreement_ci95"] = {a: [round(x / 100, 4) for x in ci["agreement"]]
                                              for a, ci in self.fidelity_ci95.items()}
                out["fidelity_images"] = len(next(iter(self.drift_images.values())))
                out["fidelity_queries"] = len(next(iter(self.agreement.values())))
        return out


class Evaluator:
    """Runs configurations on one dataset and model, sharing the VLAD vocabulary and caches."""

    def __init__(self, model: nn.Module, dataset: VPRDataset, setup: Setup):
        self.model, self.dataset, self.setup = model, dataset, setup
        unmatched = dataset.unmatched()
        if unmatched:  # Recall would count them as misses: say so before any work
            dataset.require_matches(allow_unmatched=False)
        self.cache = DescriptorCache(setup.cache_dir / "descriptors" if setup.cache_dir else None)
        # Image identity is content: a replaced file never returns the old descriptors.
        db = [file_digest(p) for p in dataset.database]
        qs = [file_digest(p) for p in dataset.queries]
        # A reversed dataset encodes its images in the forward order (queries first), so both
        # directions share one backbone pass per configuration: same images, same batches.
        self._queries_first = bool(dataset.info.get("reversed"))
        self.db_fingerprint = combine(db)
        self.fingerprint = combine(qs + db) if self._queries_first else combine(db + qs)
        self._vocab: np.ndarray | None = None
        self._baseline: dict[str, np.ndarray] | None = None
        self._policies: dict[bool, KernelPolicy] = {}
        self._base_top1: dict[str, np.ndarray] | None = None
        host = find_host(model)
        width = int(host.parts(host.blocks()[0], 0).norm1.weight.shape[0])
        self._trained: dict[str, nn.Module] = {}  # loaded once, before any work: a bad checkpoint is named now
        for name in setup.aggregators:
            if name in aggs.TRAINED:
                self._trained[name] = head = aggs.build(name, weights=setup.weights)
                if head.aggregator.dim != width:
                    raise ValueError(f"the {name} head of {setup.weights} takes {head.aggregator.dim}-d tokens but "
                                     f"the backbone gives {width}-d ones; load the backbone of the same checkpoint "
                                     "(e.g. --model dinov2_vitb14 for the official VLAD-BuFF models)")
            else:
                aggs.build(name, vocabulary=np.zeros((1, 1)))  # fail early on an unknown name
        want, have = weight_dtype(setup.dtype), next(model.parameters()).dtype
        if have != want:  # descriptors would be cached under a precision they were not computed in
            raise ValueError(f"Setup(dtype={setup.dtype!r}) needs the model's weights in {want}, but they are {have}; "
                             + (f"cast it with model.to({want})" if want != torch.float32 else
                                "load it in float32 (use dtype='bf16-weights' for a bf16-cast model)"))
        self.depth = len(host.blocks())
        side = setup.image_size // host.patch_size()
        self.num_patches = side * side
        if set(aggs.NEEDS_VOCABULARY) & set(setup.aggregators):
            self._check_vocabulary(width)
        # Every image opened and decoded before the first forward: a bad file is named now,
        # not after the database has been encoded.
        check_images(dataset.database, "database")
        check_images(dataset.queries, "query")

    def vocabulary_sample(self) -> int:
        """How many database patch tokens the VLAD vocabulary is fitted on (known before any pass:
        every batch gives min(its tokens, an equal share of ``vlad_max_tokens``))."""
        n_db, b = len(self.dataset.database), self.setup.batch_size
        per_batch = max(1, self.setup.vlad_max_tokens * b // max(1, n_db))
        sizes = [min(b, n_db - i) for i in range(0, n_db, b)]
        return sum(min(k * self.num_patches, per_batch) for k in sizes)

    def _check_vocabulary(self, width: int) -> None:
        """--vlad-clusters against the tokens it is fitted on and the descriptors' memory."""
        from ..models.config import physical_memory

        k, sample = self.setup.vlad_clusters, self.vocabulary_sample()
        if k > sample:
            raise InputError(f"--vlad-clusters {k}: the vocabulary is fitted on {sample} database patch tokens "
                             f"({len(self.dataset.database)} images x {self.num_patches} tokens, at most "
                             f"{self.setup.vlad_max_tokens}), fewer than the clusters; use --vlad-clusters <= {sample} "
                             "(32 is the default)")
        images = len(self.dataset.database) + len(self.dataset.queries)
        need, memory = 4 * images * k * width, physical_memory()
        if memory and need > memory / 2:
            raise InputError(f"--vlad-clusters {k}: VLAD descriptors of {k} x {width} = {k * width} dimensions for "
                             f"{images} images need {need / 2**30:.1f} GiB, more than half this machine's "
                             f"{memory / 2**30:.1f} GiB; use fewer clusters (32 is the default)")

    def plan(self, method: str, r: float, **options) -> tuple[MergeConfig | None, list[int]]:
        """(config, tokens removed per block) of one configuration, checked before any work:
        an unknown option or an r the schedule cannot reach at this size raises here."""
        if method == "none":
            return None, [0] * self.depth
        cfg = MergeConfig.from_options(method, r, **options)
        return cfg, merging.check_feasible(cfg, self.num_patches, self.depth)

    # -- VLAD vocabulary: database patch tokens of the unreduced model ---------------------
    def vocabulary(self) -> np.ndarray:
        if self._vocab is not None:
            return self._vocab
        # Every setting that changes the fitted centroids: the token sample depends on the batch size.
        parts = dict(kind="vlad_vocab", model=self.setup.model_id, size=self.setup.image_size,
                     k=self.setup.vlad_clusters, batch_size=self.setup.batch_size,
                     max_tokens=self.setup.vlad_max_tokens, seed=0, dtype=self.setup.dtype,
                     compiled=self.setup.compile, files=self.db_fingerprint)
        key = self.cache.key(**parts)
        vocab = self.cache.get(key)
        if vocab is None:
            collected: list[np.ndarray] = []
            rng = np.random.default_rng(0)
            per_batch = max(1, self.setup.vlad_max_tokens * self.setup.batch_size // max(1, len(self.dataset.database)))

            def take(tokens):
                t = tokens.patches.reshape(-1, tokens.patches.shape[-1]).float().numpy()
                collected.append(t[rng.choice(len(t), min(len(t), per_batch), replace=False)])

            merging.remove(self.model)
            with self._runtime():
                encode_images(self.model, self.dataset.database, {}, self.setup.image_size, self.setup.batch_size,
                              desc="VLAD vocabulary (database, unreduced)", on_tokens=take,
                              autocast_dtype=DTYPES[self.setup.dtype])
            vocab = aggs.fit_vocabulary(np.concatenate(collected), self.setup.vlad_clusters)
            self.cache.put(key, vocab, **parts)
        self._vocab = vocab
        return vocab

    def _aggregators(self) -> dict[str, nn.Module]:
        vocab = self.vocabulary() if set(aggs.NEEDS_VOCABULARY) & set(self.setup.aggregators) else None
        return {a: self._trained[a] if a in self._trained else aggs.build(a, self.setup.size_weighted, vocab)
                for a in self.setup.aggregators}

    def descriptors(self, method: str, r: float, label: str = "", size: int | None = None,
                    **options) -> tuple[dict[str, np.ndarray], int]:
        """({aggregator: [database + queries, D]}, tokens removed) of one configuration, from the
        cache when every key part matches, else computed and cached. ``size``: the input side of
        this configuration (the unreduced model only), default the setup's."""
        if size is not None and method != "none":
            raise ValueError("size= is for the unreduced model (method 'none') only")
        if size == self.setup.image_size:
            size = None
        side = size or self.setup.image_size
        if method == "none" and size is None and self._baseline is not None:  # fidelity asks for it once per row
            return self._baseline, 0
        cfg, plan = self.plan(method, r, **options)
        removed = sum(plan)
        if cfg is not None and removed == 0 and (cfg.r is None or cfg.r > 0):
            warnings.warn(
                f"{label or method} r={r:g}: at {self.setup.image_size}x{self.setup.image_size} the ViT has "
                f"{self.num_patches} patch tokens and {self.depth} blocks, so the schedule removes 0 tokens per "
                "block: this row is the unreduced model (marked in the table). Use a larger r or --size.",
                NothingMergedWarning, stacklevel=3)
        cfg_dict = {} if cfg is None else cfg.key()
        kernels, kernel_key = self.kernels_for(cfg)
        aggregators = self._aggregators()
        vocab_id = None if self._vocab is None else array_digest(self._vocab)
        parts = {
            name: dict(kind="desc", model=self.setup.model_id, size=side, method=method,
                       cfg=cfg_dict, agg=name, size_weighted=self.setup.size_weighted,
                       batch_size=self.setup.batch_size, dtype=self.setup.dtype, kernels=kernel_key,
                       compiled=self.setup.compile,
                       vocab=vocab_id if name in aggs.NEEDS_VOCABULARY else None,
                       files=self.fingerprint)
            for name in aggregators
        }
        keys = {name: self.cache.key(**p) for name, p in parts.items()}
        cached = {name: self.cache.get(k) for name, k in keys.items()}
        if any(v is None for v in cached.values()):
            with merging.patched(self.model, method, r, kernels=kernels, **options), self._runtime():
                paths = self._encode_order()
                what = (f"unreduced at {side}px" if size else "baseline (unreduced)") if method == "none" else \
                    f"{label or method} r={r:g}"
                desc = encode_images(self.model, paths, aggregators, side, self.setup.batch_size,
                                     desc=f"{self.dataset.name}: {what}",
                                     autocast_dtype=DTYPES[self.setup.dtype])
            for name, k in keys.items():
                self.cache.put(k, desc[name], **parts[name])
                cached[name] = desc[name]
        cached = {name: self._database_first(d) for name, d in cached.items()}
        if method == "none" and size is None:
            self._baseline = cached
        return cached, removed

    def _encode_order(self) -> list[Path]:
        """The images in the order one backbone pass encodes them (and the cache stores them)."""
        d = self.dataset
        return d.queries + d.database if self._queries_first else d.database + d.queries

    def _database_first(self, desc: np.ndarray) -> np.ndarray:
        """``desc`` in encode order -> ``[database + queries, D]``."""
        if not self._queries_first:
            return desc
        nq = len(self.dataset.queries)
        return np.concatenate([desc[nq:], desc[:nq]])

    @contextmanager
    def _runtime(self):
        """Inside: ``model.forward_features`` as the backbone passes run it: eager, or with
        ``Setup.compile`` one torch.compile'd graph of the model as patched now (static shapes; a
        last, smaller batch compiles once more), with inductor freezing where the weights are
        cast (bf16-weights, as deployed). Graphs are dropped on exit, so no configuration reuses
        another's or runs into dynamo's recompile limit (which would fall back to eager)."""
        if not self.setup.compile:
            yield
            return
        import torch._inductor.config as inductor_config

        model = self.model
        dtype = next(model.parameters()).dtype
        amp = DTYPES[self.setup.dtype]
        side = self.setup.image_size
        with torch.inference_mode(), torch.autocast("cpu", dtype=amp or torch.float32, enabled=amp is not None):
            # one eager call caches the merge plan of this input size: the graph then does not change
            model.forward_features(torch.zeros(1, 3, side, side, dtype=dtype))
        torch._dynamo.reset()
        model.forward_features = torch.compile(model.forward_features, dynamic=False)  # shadows the method
        try:
            with inductor_config.patch(freezing=self.setup.dtype in WEIGHT_DTYPES):
                yield
        finally:
            del model.forward_features
            torch._dynamo.reset()

    def _activation_dtype(self) -> torch.dtype:
        """The dtype the backbone's activations have in this setup: autocast's, else the weights'."""
        return DTYPES[self.setup.dtype] or weight_dtype(self.setup.dtype)

    def kernels_for(self, cfg: MergeConfig | None) -> tuple[KernelPolicy | None, dict | None]:
        """(the kernel policy this configuration is patched with, its cache-key part). The policy
        is resolved once per evaluator from ``Setup.kernels`` (two: one that builds the C++
        kernels for configurations using PAGTM's attention or pair selection, one that does not),
        and the same object runs the configuration and names its paths in the key."""
        if cfg is None:
            return None, None
        attention, select = uses_kernels(cfg, self.depth)
        select = select and not self.setup.compile  # compiled graphs select in torch ops
        need = attention or select
        if need not in self._policies:
            device = next(self.model.parameters()).device
            self._policies[need] = resolve_kernels(self.setup.kernels, device, need, need)
        policy = self._policies[need]
        # compiled graphs merge in torch ops and run SDPA
        eager = not self.setup.compile
        return policy, policy.key(self._activation_dtype(), attention, select, merge=eager, plain=eager)

    def _baseline_top1(self, base: dict[str, np.ndarray], n_db: int) -> dict[str, np.ndarray]:
        """Top-1 database match of every query for the unreduced model, searched once per evaluator."""
        if self._base_top1 is None:
            self._base_top1 = {name: search(d[:n_db], d[n_db:], 1)[:, 0] for name, d in base.items()}
        return self._base_top1

    def run(self, method: str, r: float, label: str = "", fidelity: bool = False, size: int | None = None,
            **options) -> Result:
        """One configuration: ``method`` "none" is the unreduced model (``size``: at that input side).

        Every Recall@N comes with its 95% bootstrap interval over queries; ``fidelity`` also
        compares the descriptors with the unreduced model's (drift, top-1 agreement)."""
        start = time.perf_counter()
        desc, removed = self.descriptors(method, r, label, size=size, **options)
        res = self.score(method, r, desc, removed, label, fidelity, **options)
        res.seconds = time.perf_counter() - start
        return res

    def score(self, method: str, r: float, desc: dict[str, np.ndarray], removed: int, label: str = "",
              fidelity: bool = False, **options) -> Result:
        """The :class:`Result` of descriptors ``desc`` ({aggregator: [database + queries, D]}, from
        :meth:`descriptors`) of one configuration: Recall@N with bootstrap intervals, and with
        ``fidelity`` the drift and top-1 agreement against the unreduced model."""
        n_db = len(self.dataset.database)
        res = Result(method, r if method != "none" else 0.0, options, {}, 0.0, label, removed, self.num_patches)
        for name, d in desc.items():
            pred = search(d[:n_db], d[n_db:], max(RECALL_VALUES), self.setup.index, self.setup.nprobe)
            res.recalls[name] = recall_at_n(pred, self.dataset.positives, RECALL_VALUES)
            res.hits[name] = hits_at_n(pred, self.dataset.positives, RECALL_VALUES)
            res.ci95[name] = {n: bootstrap_ci(h) for n, h in res.hits[name].items()}
            res.top1[name] = pred[:, 0]
        if fidelity:
            base, _ = self.descriptors("none", 0.0, "baseline")
            ref_top1 = self._baseline_top1(base, n_db)
            for name, d in desc.items():
                res.drift_images[name] = image_drift(base[name], d)
                res.agreement[name] = agreement_hits(ref_top1[name], res.top1[name])
                res.set_fidelity(name)
        return res


def resize_row(evaluator: Evaluator, r: float, method: str, fidelity: bool = True, **options) -> Result:
    """The equal-compute alternative to ``method`` at ``r``: the unreduced model at the input of
    equal FLOPs (:func:`equal_flops_size`), as a row at that r (``method`` RESIZE)."""
    side = equal_flops_size(evaluator.model, evaluator.setup.image_size, method, r, **options)
    res = evaluator.run("none", 0.0, label=f"unreduced {side}px (FLOPs of r={r:g})", fidelity=fidelity, size=side)
    res.method, res.r, res.image_size = RESIZE, r, side
    res.num_patches = (side // find_host(evaluator.model).patch_size()) ** 2
    return res


def table(evaluator: Evaluator, methods: list[str], rs: list[float], options: dict | None = None,
          equal_flops: bool = False, schedules: Sequence[dict] = ({},)) -> list[Result]:
    """Table I: the unreduced baseline once, then every method at every r (``options`` for all
    reduction methods, e.g. one attention rule); ``equal_flops``: after each r's methods, the
    unreduced model at the input size of equal FLOPs (:func:`resize_row`, sized for the first
    method at the first schedule). ``schedules``: options of each schedule, rows side by side
    (``{}``: per block; ``{"schedule": "stages"}``: labelled "tome (stages)")."""
    options = options or {}
    for r in rs:  # every configuration checked before the first one runs
        for m in methods:
            for sched in schedules:
                evaluator.plan(m, r, **options, **(sched if m != "none" else {}))
    reduced = [m for m in methods if m != "none"]
    if equal_flops and not reduced:
        raise ValueError("equal_flops needs a reduction method to match the FLOPs of")
    results = []
    if "none" in methods:
        results.append(evaluator.run("none", 0.0, label="baseline"))
    for r in rs:
        for sched in schedules:
            for m in reduced:
                label = f"{m}{schedule_suffix(sched)}" if sched else ""
                results.append(evaluator.run(m, r, label=label, fidelity="none" in methods, **options, **sched))
        if equal_flops:
            results.append(resize_row(evaluator, r, reduced[0], fidelity="none" in methods, **options,
                                      **schedules[0]))
    return results


def schedule_suffix(options: dict) -> str:
    """" (stages)" / " (stages 3,6,9)" for a stage schedule's options, "" for the per-block one."""
    if options.get("schedule") != "stages":
        return ""
    stages = options.get("stages")
    return " (stages" + (" " + ",".join(map(str, stages)) if stages else "") + ")"


def pool(a: list[Result], b: list[Result]) -> list[Result]:
    """Two runs of the same configurations on disjoint query sets (e.g. both GardensPoint
    directions) as one: per-query hits concatenated, so Recall, its interval and the paired
    tests count every query once; top-1 agreement over both directions' queries; drift over the
    images once (both directions describe the same images: the first direction's per-image drift,
    so no image counts twice in its test)."""
    out = []
    for x, y in zip(a, b, strict=True):
        if (x.method, x.r, x.label) != (y.method, y.r, y.label):
            raise ValueError(f"cannot pool {x.label or x.method} with {y.label or y.method}")
        res = Result(x.method, x.r, x.options, {}, x.seconds + y.seconds, x.label, x.tokens_removed, x.num_patches,
                     image_size=x.image_size, backbone=x.backbone)
        nx, ny = len(next(iter(x.top1.values()))), len(next(iter(y.top1.values())))
        for agg in x.recalls:
            res.hits[agg] = {n: np.concatenate([x.hits[agg][n], y.hits[agg][n]]) for n in x.hits[agg]}
            res.recalls[agg] = {n: 100.0 * float(h.mean()) for n, h in res.hits[agg].items()}
            res.ci95[agg] = {n: bootstrap_ci(h) for n, h in res.hits[agg].items()}
            res.top1[agg] = np.concatenate([x.top1[agg], y.top1[agg]])
            if agg in x.drift:
                res.drift[agg] = (x.drift[agg] + y.drift[agg]) / 2
                res.top1_agreement[agg] = (nx * x.top1_agreement[agg] + ny * y.top1_agreement[agg]) / (nx + ny)
            if agg in x.drift_images:
                res.drift_images[agg] = x.drift_images[agg]
                res.agreement[agg] = np.concatenate([x.agreement[agg], y.agreement[agg]])
                res.set_fidelity(agg)
        out.append(res)
    return out


def paired_tests(results: list[Result], aggregators: list[str], n: int = 1) -> list[dict]:
    """Every paired test of a table, in three families, each Holm-Bonferroni corrected on its own
    (:func:`holm`; ``p_holm``, and ``significant`` only after the correction):

    - ``recall``: exact McNemar on Recall@n hits, every pair of reduction rows at the same r, each
      of them against the baseline, and a smaller backbone's row (BACKBONE) against the baseline
      and every row at every r;
    - ``agreement``: exact McNemar on top-1 agreement with the unreduced model (per query), and
    - ``drift``: Wilcoxon's signed-rank test on per-image descriptor drift, both between every
      pair of rows that have them (any r: methods, the equal-FLOPs input; not the baseline or a
      smaller backbone, whose descriptors are the reference or live in another space).

    Every aggregator's tests belong to its measure's family."""
    base = next((x for x in results if x.method == "none"), None)
    backbones = [x for x in results if x.method == BACKBONE]
    out = []
    plan = [(0.0, [(base, b) for b in backbones] if base is not None else [])]
    for r in sorted({x.r for x in results if x.method not in ("none", BACKBONE)}):
        group = [x for x in results if x.method not in ("none", BACKBONE) and x.r == r]
        pairs = [(base, x) for x in group] if base is not None else []
        pairs += [(a, b) for i, a in enumerate(group) for b in group[i + 1:]]
        pairs += [(b, x) for b in backbones for x in group]
        plan.append((r, pairs))
    for r, pairs in plan:
        for a, b in pairs:
            for agg in aggregators:
                p = mcnemar_exact(a.hits[agg][n], b.hits[agg][n])
                out.append({"family": "recall", "r": r, "aggregator": agg, "metric": f"R@{n}",
                            "a": a.label or a.method, "b": b.label or b.method, "a_r": a.r, "b_r": b.r,
                            "a_recall": a.recalls[agg][n], "b_recall": b.recalls[agg][n],
                            "a_value": a.recalls[agg][n], "b_value": b.recalls[agg][n], "n": len(a.hits[agg][n]),
                            "p": p})
    faithful = [x for x in results if x.drift_images]
    for i, a in enumerate(faithful):
        for b in faithful[i + 1:]:
            for agg in aggregators:
                if agg not in a.drift_images or agg not in b.drift_images:
                    continue
                common = {"r": a.r if a.r == b.r else None, "aggregator": agg, "a": a.label or a.method,
                          "b": b.label or b.method, "a_r": a.r, "b_r": b.r}
                out.append({"family": "agreement", **common, "metric": "top-1 agreement %",
                            "a_value": 100 * a.top1_agreement[agg], "b_value": 100 * b.top1_agreement[agg],
                            "n": len(a.agreement[agg]), "p": mcnemar_exact(a.agreement[agg], b.agreement[agg])})
                out.append({"family": "drift", **common, "metric": "drift",
                            "a_value": a.drift[agg], "b_value": b.drift[agg], "n": len(a.drift_images[agg]),
                            "p": wilcoxon_signed_rank(a.drift_images[agg], b.drift_images[agg])})
    for family in ("recall", "agreement", "drift"):
        members = [t for t in out if t["family"] == family]
        for t, adjusted in zip(members, holm([t["p"] for t in members])):
            t.update(p_holm=adjusted, family_size=len(members), significant=adjusted < ALPHA,
                     significant_uncorrected=t["p"] < ALPHA)
    return out


FAMILY_TITLES = {"recall": "Recall@1, exact McNemar on per-query hits",
                 "agreement": "top-1 agreement with the unreduced model, exact McNemar on per-query agreement",
                 "drift": "descriptor drift, Wilcoxon signed-rank on per-image drift"}


def _where(t: dict) -> str:
    return f"r={t['r']:g}" if t.get("r") is not None else f"r={t['a_r']:g} vs {t['b_r']:g}"


def _p(p: float) -> str:
    """A p-value as printed; below float64's range (thousands of images, a clear shift) as a bound."""
    return f"{p:.3g}" if p > 0 else "<1e-300"


def _value(t: dict) -> str:
    fmt = "{:.4f}" if t["family"] == "drift" else "{:.1f}"
    return f"{fmt.format(t['a_value'])} vs {fmt.format(t['b_value'])}"


def tests_markdown(tests: list[dict]) -> str:
    """Each family of paired tests: how many, how many significant after Holm's correction, and
    those (with the raw and the adjusted p)."""
    lines = []
    for family, title in FAMILY_TITLES.items():
        members = [t for t in tests if t["family"] == family]
        if not members:
            continue
        sig = [t for t in members if t["significant"]]
        raw = sum(t["significant_uncorrected"] for t in members)
        head = (f"{title} ({len(members)} tests, n = {members[0]['n']} per test; Holm-corrected): {len(sig)} "
                f"significant at {ALPHA} ({raw} before the correction)")
        lines.append(head + (":" if sig else "."))
        lines += [f"- {t['a']} vs {t['b']} at {_where(t)}, {t['aggregator']}: {_value(t)}, p={_p(t['p'])}, "
                  f"Holm p={_p(t['p_holm'])}" for t in sorted(sig, key=lambda t: t["p"])]
    return "\n".join(lines)


def evidence_markdown(results: list[Result], aggregators: list[str], tests: list[dict], n: int = 1) -> str:
    """R@n with its 95% interval, drift and top-1 agreement (with their intervals) per row, and
    the paired tests by family."""
    lines = ["| Method | r | " + " | ".join(f"{a.upper()} R@{n} [95% CI]" for a in aggregators)
             + " | " + " | ".join(f"{a.upper()} drift / top-1 agr. [95% CI]" for a in aggregators) + " |",
             "|---|---|" + "---|" * (2 * len(aggregators))]
    for x in results:
        cells = [f"{x.recalls[a][n]:.1f} [{x.ci95[a][n][0]:.1f}, {x.ci95[a][n][1]:.1f}]" for a in aggregators]
        fid = [_fidelity_cell(x, a) for a in aggregators]
        lines.append(f"| {x.label or x.method} | {x.r:g} | " + " | ".join(cells + fid) + " |")
    lines.append("")
    lines.append(tests_markdown(tests))
    return "\n".join(lines)


def _fidelity_cell(x: Result, agg: str) -> str:
    if agg not in x.drift:
        return "-"
    if agg not in x.fidelity_ci95:
        return f"{x.drift[agg]:.4f} / {100 * x.top1_agreement[agg]:.1f}%"
    (lo, hi), (alo, ahi) = x.fidelity_ci95[agg]["drift"], x.fidelity_ci95[agg]["agreement"]
    return f"{x.drift[agg]:.4f} [{lo:.4f}, {hi:.4f}] / {100 * x.top1_agreement[agg]:.1f}% [{alo:.1f}, {ahi:.1f}]"


def ablation_configs(method: str, readings: bool = False) -> list[tuple[str, str, dict]]:
    """(method, label, options) of every row ``ablation`` runs: the method's declared ``ablation``
    (or, for a method with readings but no ablation, its default), plus with ``readings`` its
    other readings and the rows it sets beside them. A ValueError names the methods that have some."""
    cls = merging.registry.method_class(method) if method != "none" else None
    if cls is None or not (cls.ablation or (readings and cls.readings)):
        names = merging.registry.names()
        having = [m for m in names if merging.registry.method_class(m).ablation]
        read = [m for m in names if merging.registry.method_class(m).readings and m not in having]
        raise ValueError(f"{method} declares no ablation; methods with one: {', '.join(having)}"
                         + (f"; with --readings also: {', '.join(read)}" if read else ""))
    configs = [(method, label, opts) for label, opts in cls.ablation.items()] or [(method, method, {})]
    if readings:
        configs += [(method, f"{method} {label}", opts) for label, opts in cls.readings.items()]
        configs += list(cls.reading_references)
    return configs


def ablation(evaluator: Evaluator, r: float, readings: bool = False, method: str = "pagtm",
             schedule: dict | None = None) -> list[Result]:
    """Table II: the configurations ``method`` declares in its ``ablation`` (PAGTM: four, each
    adding one component); ``readings`` adds the method under each other reading of its paper or
    code (``readings``) and the rows it declares beside them (``reading_references``; PAGTM: ToMe
    at the same r, and protection alone: Top-K pruning by PAGTM's own importance). ``schedule``:
    every row's schedule options (default per block)."""
    configs = [(m, label, {**opts, **(schedule or {})}) for m, label, opts in ablation_configs(method, readings)]
    for method, _, opts in configs:
        evaluator.plan(method, r, **opts)
    return [evaluator.run(method, r, label=label, fidelity=True, **opts) for method, label, opts in configs]


def markdown(results: list[Result], aggregators: list[str], ns=(1, 5)) -> str:
    """A Markdown table shaped like the paper's Table I (R@1 / R@5 per aggregator), with each
    row's measured ms per image and paired speed-up per batch size where it was timed."""
    batches = sorted({b for res in results for b in res.timing})
    head = ("| Method | r | " + " | ".join(f"{a.upper()} R@{n}" for a in aggregators for n in ns)
            + "".join(f" | ms/img b{b} | speed-up b{b}" for b in batches) + " |")
    sep = "|---|---|" + "---|" * (len(aggregators) * len(ns) + 2 * len(batches))
    lines = [head, sep]
    reduced = [res for res in results if res.method != "none" and not res.merges_nothing]
    best = {(a, n): max(res.recalls[a][n] for res in reduced) for a in aggregators for n in ns} if reduced else {}
    for res in results:
        cells = []
        for a in aggregators:
            for n in ns:
                v = res.recalls[a][n]
                bold = res in reduced and abs(v - best.get((a, n), -1)) < 1e-9
                cells.append(f"**{v:.2f}**" if bold else f"{v:.2f}")
        for b in batches:
            t = res.timing.get(b)
            cells += [f"{t['ms']:.1f}", f"x{t['speedup']:.2f}"] if t else ["", ""]
        mark = " (merges nothing)" if res.merges_nothing else ""
        lines.append(f"| {res.label or res.method}{mark} | {res.r:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def model_id(name: str, weights: str | None) -> str:
    """Identity of the weights for cache keys."""
    if weights is None:
        return f"{name}:embedded:{embedded.CONVERTER_VERSION}"
    p = Path(weights)
    if p.is_file():  # content, not name or mtime: a re-trained checkpoint at the same path is new
        return f"{name}:{p.name}:{file_digest(p)}"
    return f"{name}:{weights}"


__all__ = ["ATTENTION_RULES", "Evaluator", "NothingMergedWarning", "Result", "Setup", "ablation", "evidence_markdown",
           "markdown", "model_id", "paired_tests", "pool", "table"]
