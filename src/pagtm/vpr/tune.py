"""Is reduction worth it here? The best configuration for this machine, model and images.

A user who wants a faster backbone can also feed a smaller image. :func:`tune` searches method x
r x input size x precision (the unreduced model at smaller inputs included), measures each
configuration's latency on this machine (paired against the unreduced model at full size, warm,
interleaved) and its quality on the user's images, and picks one for what the user asks:

- ``budget_ms``: the best quality within that many milliseconds per image at the batch size;
- ``max_drop``: the fastest configuration within that many points of the unreduced model.

Quality is Recall@1 of one aggregator where the images have ground truth (a VPR dataset), else
label-free (:func:`self_retrieval_agreement`). The search is pruned in two ways, both stated in
the report: latency is measured for every configuration (cheap), quality only where it can
change the answer; along one chain (the same method, input size and precision) quality is taken
not to rise with r, so within a budget only the smallest r that fits is evaluated, and for a
maximum drop configurations are evaluated fastest first until one passes. Then a fine stage
evaluates r +- ``fine_step`` around the choice. ``exhaustive=True`` evaluates everything.

Latency is cached per machine in the output folder and quality in pagtm's descriptor cache, so
an interrupted search resumes where it stopped.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .. import merging
from ..errors import InputError
from ..merging.hosts import find_host

CONFIG_FORMAT = "pagtm-config/1"
# How a configuration runs: eager torch, torch.compile (dynamic=False, inductor freezing: weights
# pre-packed, inference only), or exported to ONNX and run by ONNX Runtime or OpenVINO. A compiled
# graph merges exactly the tokens eager merges (tested), and an exported one is checked against
# eager before it is timed (bench.runtimes.EXPORT_TOLERANCE), so the quality of every runtime is
# the eager configuration's; only its latency is measured apart.
RUNTIMES = ("eager", "compile", "onnxruntime", "openvino")
EXPORTED = ("onnxruntime", "openvino")
# Exported graphs are searched in float32 only: their quality is the eager twin's, and only a
# float32 export can be checked to compute what eager computes.
EXPORTED_PRECISIONS = ("fp32",)
RESIZE_MIN_FRACTION = 0.6  # the unreduced model is tried down to this fraction of the input side


@dataclass(frozen=True)
class Candidate:
    """One configuration: ``method`` "none" is the unreduced model (at ``size``)."""

    method: str
    r: float
    size: int
    precision: str = "fp32"
    options: tuple[tuple[str, object], ...] = ()
    runtime: str = "eager"  # or "compile" (torch.compile, inductor freezing), "onnxruntime", "openvino" (RUNTIMES)

    @property
    def label(self) -> str:
        head = "unreduced" if self.method == "none" else f"{self.method} r={self.r:g}"
        opts = "".join(f" {k}={v}" for k, v in self.options)
        return (f"{head}{opts} @{self.size}px" + ("" if self.precision == "fp32" else f" {self.precision}")
                + ("" if self.runtime == "eager" else f" {self.runtime}"))

    @property
    def chain(self) -> tuple:
        """Configurations that differ only in r."""
        return (self.method, self.size, self.precision, self.options, self.runtime)


@dataclass
class Point:
    """A candidate with what was measured: ``ms`` per image at the batch size (the unreduced model's
    median over the whole search divided by ``speedup``, the paired ratio to it), ``quality`` Recall@1 (%) or label-free
    top-1 agreement (%), with its 95% interval; None where not evaluated (pruned)."""

    candidate: Candidate
    ms: float
    speedup: float
    gflops: float
    quality: float | None = None
    ci95: tuple[float, float] | None = None
    drift: float | None = None
    hits: np.ndarray | None = field(default=None, repr=False, compare=False)  # per query, for the paired test
    p: float | None = None  # exact McNemar against the unreduced model (the front's points)
    p_holm: float | None = None  # the same, Holm-corrected over the front

    def row(self) -> dict:
        return {"label": self.candidate.label, **asdict(self.candidate), "options": dict(self.candidate.options),
                "ms_per_image": round(self.ms, 3), "speedup": round(self.speedup, 4), "gflops": round(self.gflops, 3),
                "quality": None if self.quality is None else round(self.quality, 2),
                "ci95": None if self.ci95 is None else [round(v, 2) for v in self.ci95],
                "drift": None if self.drift is None else round(self.drift, 6),
                **({} if self.p is None else {"p_vs_reference": self.p, "p_holm": self.p_holm,
                                              "significant": self.p_holm < 0.05})}


@dataclass
class Space:
    """What :func:`tune` searches. Empty ``methods``: every registered method (read at call time)."""

    methods: Sequence[str] = ()
    rs: Sequence[float] = (0.3, 0.5, 0.7)
    size_steps: int = 2  # the reduced methods also at the input side minus 2k patches, k = 1..size_steps
    precisions: Sequence[str] = ("fp32",)
    fine_step: float = 0.1
    runtimes: Sequence[str] = ("eager",)  # RUNTIMES; "compile" costs about a minute per configuration to build,
    # an exported runtime an ONNX export (1-2 min for ViT-S/14 on a 2-core CPU) and one check against eager
    # each method under each schedule: per block (the paper's) and stages (3 merge steps, the same FLOPs)
    schedules: Sequence[str] = ("blocks", "stages")


def candidates(space: Space, size: int, patch: int) -> list[Candidate]:
    """Every configuration of ``space`` at input side ``size``: the unreduced model at each patch
    multiple from RESIZE_MIN_FRACTION of it up to it, each method at each r at ``size`` and
    ``size_steps`` smaller sides, in every runtime (exported ones in EXPORTED_PRECISIONS only).
    A runtime that is unknown or not installed is an InputError before anything runs."""
    methods = list(space.methods) or list(merging.METHODS)
    out: list[Candidate] = []
    smallest = max(patch, math.ceil(RESIZE_MIN_FRACTION * size / patch) * patch)
    bad = [r for r in space.runtimes if r not in RUNTIMES]
    if bad:
        raise InputError(f"--runtimes {', '.join(bad)}: choose from {', '.join(RUNTIMES)}")
    from ..bench.runtimes import runtime_unavailable

    for runtime in space.runtimes:
        why = runtime_unavailable(runtime) if runtime in EXPORTED else None
        if why is not None:
            raise InputError(f"--runtimes {runtime}: {why}")
        for precision in space.precisions:
            if runtime in EXPORTED and precision not in EXPORTED_PRECISIONS:
                continue
            for side in range(size, smallest - 1, -patch):
                out.append(Candidate("none", 0.0, side, precision, runtime=runtime))
            for k in range(space.size_steps + 1):
                side = size - 2 * k * patch
                if side < patch:
                    break
                out.extend(Candidate(m, float(r), side, precision, schedule_options(sched), runtime)
                           for sched in space.schedules for m in methods if m != "none" for r in space.rs)
    return out


def schedule_options(schedule: str) -> tuple[tuple[str, object], ...]:
    """A candidate's options for a schedule: none for the paper's per-block one."""
    from ..merging.schedule import SCHEDULES

    if schedule not in SCHEDULES:
        raise InputError(f"--schedule {schedule}: choose from {', '.join(SCHEDULES)}")
    return () if schedule == "blocks" else (("schedule", schedule),)


def pareto_front(points: Iterable[Point]) -> list[Point]:
    """The evaluated points no other beats on both latency and quality, fastest first."""
    done = sorted((p for p in points if p.quality is not None), key=lambda p: (p.ms, -p.quality))
    front: list[Point] = []
    for p in done:
        if not front or p.quality > front[-1].quality:
            front.append(p)
    return front


def check_goal(budget_ms: float | None, max_drop: float | None) -> None:
    """Exactly one goal, a finite number in its range: ``budget_ms`` > 0, ``max_drop`` >= 0."""
    if (budget_ms is None) == (max_drop is None):
        raise InputError("give one of --budget-ms and --max-drop")
    if budget_ms is not None and not (math.isfinite(budget_ms) and budget_ms > 0):
        raise InputError(f"--budget-ms must be a finite number of milliseconds > 0, got {budget_ms:g}")
    if max_drop is not None and not (math.isfinite(max_drop) and max_drop >= 0):
        raise InputError(f"--max-drop must be a finite number of points >= 0, got {max_drop:g}")


def to_evaluate_for_budget(points: Sequence[Point], budget_ms: float) -> list[Point]:
    """Within the budget: the smallest r of every chain (a larger r of the same method, size and
    precision is taken to be no better) and, per precision, the unreduced model's largest input
    (a smaller one taken to be no better); slowest first."""
    best: dict[tuple, Point] = {}
    for p in points:
        if p.ms > budget_ms:
            continue
        c = p.candidate
        chain, rank = (("none", c.precision, c.runtime), c.size) if c.method == "none" else (c.chain, -c.r)
        if chain not in best or rank > best[chain][0]:
            best[chain] = (rank, p)
    return sorted((p for _, p in best.values()), key=lambda p: -p.ms)


def choose(points: Sequence[Point], reference: Point, budget_ms: float | None = None,
           max_drop: float | None = None) -> tuple[Point | None, str]:
    """The configuration asked for (a budget or a maximum drop) among the evaluated points, and why (one sentence).
    Ties in quality go to the faster one; None (with the reason) where nothing meets it."""
    done = [reference] + [p for p in points if p.quality is not None and p is not reference]
    if budget_ms is not None:
        fits = [p for p in done if p.ms <= budget_ms]
        if not fits:
            return None, f"no evaluated configuration runs within {budget_ms:g} ms per image here"
        pick = max(fits, key=lambda p: (p.quality, -p.ms))
        return pick, (f"the highest quality ({pick.quality:.1f}) of the {len(fits)} evaluated configurations within "
                      f"{budget_ms:g} ms per image ({pick.ms:.1f} ms, x{pick.speedup:.2f} the unreduced model)")
    if max_drop is None:
        raise ValueError("choose needs budget_ms or max_drop")
    ok = [p for p in done if reference.quality - p.quality <= max_drop]
    pick = min(ok, key=lambda p: (p.ms, -p.quality))  # the reference itself always qualifies
    return pick, (f"the fastest ({pick.ms:.1f} ms per image, x{pick.speedup:.2f}) of the {len(ok)} evaluated "
                  f"configurations within {max_drop:g} points of the unreduced model ({reference.quality:.1f}; "
                  f"this one {pick.quality:.1f})")


def search(points: Sequence[Point], reference: Point, evaluate: Callable[[Point], None],
           budget_ms: float | None = None, max_drop: float | None = None, exhaustive: bool = False,
           refine: Callable[[Point], Sequence[Point]] | None = None) -> tuple[Point | None, str, list[Point]]:
    """Evaluate quality where it can change the answer (module docstring), then refine around the
    choice. ``evaluate(point)`` fills ``point.quality``; ``refine(choice)`` returns new latency-
    measured points near it (the fine stage). Returns (choice, why, every point)."""
    if (budget_ms is None) == (max_drop is None):
        raise ValueError("give exactly one of budget_ms and max_drop")
    points = list(points)
    if reference.quality is None:
        evaluate(reference)
    if exhaustive:
        for p in points:
            if p.quality is None:
                evaluate(p)
    elif budget_ms is not None:
        for p in to_evaluate_for_budget(points, budget_ms):
            if p.quality is None:
                evaluate(p)
    else:
        for p in sorted(points, key=lambda p: p.ms):
            if p.quality is None:
                evaluate(p)
            if reference.quality - p.quality <= max_drop:
                break
    pick, why = choose(points, reference, budget_ms, max_drop)
    if pick is not None and refine is not None and pick.candidate.method != "none":
        extra = refine(pick)  # all of them reported; quality only where it can be chosen
        for p in extra:
            if budget_ms is None or p.ms <= budget_ms:
                evaluate(p)
        points += extra
        pick, why = choose(points, reference, budget_ms, max_drop)
    return pick, why, points


# -- measuring on this machine -------------------------------------------------------------

def _forward(model: nn.Module, cand: Candidate, batch: int, device, kernels=None) -> Callable[[], object]:
    """One forward of ``cand`` on seeded noise; a compiled candidate gets its own patched copy of
    ``model`` and graph, an exported one its checked ONNX session (:func:`_exported_forward`),
    both built here, so that is not timed."""
    from .encode import DTYPES

    x = torch.randn(batch, 3, cand.size, cand.size, generator=torch.Generator().manual_seed(0)).to(device)
    amp = DTYPES[cand.precision]
    if cand.runtime in EXPORTED:
        return _exported_forward(model, cand, x, kernels)
    if cand.runtime == "compile":
        from ..bench.runtimes import compiled_runner

        def patch(m: nn.Module) -> None:
            merging.remove(m)
            if cand.method != "none":
                merging.apply(m, cand.method, cand.r, kernels=kernels, **dict(cand.options))

        return compiled_runner(model, patch, x, amp)

    def run():
        with torch.autocast(device.type, dtype=amp or torch.float32, enabled=amp is not None):
            return model.forward_features(x)

    return run


def _exported_forward(model: nn.Module, cand: Candidate, x: torch.Tensor, kernels=None) -> Callable[[], object]:
    """``cand`` exported to ONNX (a temporary file) and loaded in its runtime, after checking that
    its outputs on ``x`` are eager's within ``EXPORT_TOLERANCE``: its quality is taken from the
    eager twin, so an export that computes something else is an error, not a data point."""
    import tempfile

    from ..bench.runtimes import EXPORT_TOLERANCE, export_onnx, exported_difference, session

    if x.device.type != "cpu":
        raise InputError(f"--runtimes {cand.runtime} runs on the CPU, and this model is on {x.device}")
    with merging.patched(model, cand.method, cand.r, kernels=kernels, **dict(cand.options)):
        with tempfile.TemporaryDirectory() as tmp:
            path = export_onnx(model, Path(tmp) / "model.onnx", cand.size, x.shape[0])
            call = session(cand.runtime, path, cand.precision)  # the graph is in memory from here on
        diff = exported_difference(model, call, x)
    if not diff <= EXPORT_TOLERANCE:
        raise RuntimeError(f"{cand.label}: the exported graph differs from eager by {diff:.2e} (tolerance "
                           f"{EXPORT_TOLERANCE:g}), so eager's quality would not be its quality; search it without "
                           f"--runtimes {cand.runtime}")
    images = x.float().numpy()
    return lambda: call(images)


def measure_latency(model: nn.Module, cands: Sequence[Candidate], reference: Candidate, batch: int,
                    repeats: int = 5, warmup: int = 2, kernels=None,
                    progress=None) -> dict[Candidate, tuple[float, float, float]]:
    """{candidate: (ms per image, paired speed-up against ``reference``, the reference's ms per
    image in the same turns)}: each candidate's forward timed right after the reference's,
    ``repeats`` times after ``warmup`` forwards (one forward at a size meets every token count of
    it), the model patched for each turn."""
    from ..bench.throughput import time_callables

    device = next(model.parameters()).device
    out: dict[Candidate, tuple[float, float]] = {}
    ref_label = "reference"
    ref_run = _forward(model, reference, batch, device)

    def patch(c: Candidate):
        def go():
            merging.remove(model)
            if c.method != "none":
                merging.apply(model, c.method, c.r, kernels=kernels, **dict(c.options))
        return go

    for c in cands:
        runners = {ref_label: ref_run, c.label: _forward(model, c, batch, device, kernels)}  # a graph is built here
        prepare = {ref_label: patch(reference)}
        if c.runtime == "eager":  # compiled and exported candidates run their own patched copy or graph
            prepare[c.label] = patch(c)
        with torch.inference_mode():
            timings, _ = time_callables(runners, batch, repeats, warmup=warmup, prepare=prepare, baseline=ref_label)
            t = timings[c.label]
            ref_ms = 1000 * statistics.median(t.baseline_seconds or t.seconds) / batch
            out[c] = (1000 * t.median / batch, t.speedup_adjacent or 1.0, ref_ms)
            if progress is not None:
                progress(c)
    merging.remove(model)
    return out


def timing_estimate(model: nn.Module, count: int, size: int, batch: int, repeats: int, warmup: int = 2) -> float:
    """Seconds :func:`measure_latency` will take for ``count`` configurations, from one warm
    forward of the unreduced model here (each turn runs it and the configuration, at most as slow)."""
    import time

    x = torch.zeros(batch, 3, size, size, device=next(model.parameters()).device)
    with torch.inference_mode():
        model.forward_features(x)
        start = time.perf_counter()
        model.forward_features(x)
    return count * (repeats + warmup) * 2 * (time.perf_counter() - start)


def flops(model: nn.Module, c: Candidate) -> float:
    """GFLOPs per image of ``c`` (the full count, attention included)."""
    from ..bench.flops import count_flops

    device = next(model.parameters()).device
    with merging.patched(model, c.method, c.r, **dict(c.options)):
        return count_flops(model, torch.zeros(1, 3, c.size, c.size, device=device)).gflops()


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
    from .stats import bootstrap_ci

    return 100 * float(np.mean(hits)), bootstrap_ci(hits)


# -- the written configuration -------------------------------------------------------------

def _field_problem(name: str, value) -> str | None:
    """Why ``value`` cannot be the config field ``name`` (its type and range), or None."""
    from ..models import MODEL_CONFIGS
    from .encode import PRECISIONS

    def integer(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    if name == "method":
        allowed = ("none",) + tuple(merging.registry.names())
        return None if value in allowed else f"is not a method; choose from {', '.join(allowed)}"
    if name == "r":
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and 0 <= value < 1
        return None if ok else "is not a fraction in [0, 1) (0.5 removes half the patch tokens)"
    if name in ("options", "measured"):
        return None if isinstance(value, dict) else "is not a JSON object"
    if name == "image_size":
        if not integer(value):
            return "is not a whole number of pixels (write it without quotes, e.g. 322)"
        return None if value >= 14 and value % 14 == 0 else "is not a positive multiple of the patch size 14"
    if name == "precision":
        return None if value in PRECISIONS else f"is not a precision; choose from {', '.join(PRECISIONS)}"
    if name == "model":
        return None if value in MODEL_CONFIGS else f"is not a model; choose from {', '.join(MODEL_CONFIGS)}"
    if name == "weights":
        return None if value is None or isinstance(value, str) else "is not a checkpoint path or null"
    if name == "batch_size":
        return None if integer(value) and value >= 1 else "is not a whole number >= 1"
    if name == "runtime":
        return None if value in RUNTIMES else f"is not a runtime; choose from {', '.join(RUNTIMES)}"
    if name == "chosen_because":
        return None if isinstance(value, str) else "is not text"
    return None


@dataclass
class TunedConfig:
    """What :func:`tune` chose, as written to ``config.json`` and read by ``pagtm.apply(model,
    config=PATH)`` and every command's ``--config``."""

    method: str
    r: float
    options: dict = field(default_factory=dict)
    image_size: int = 322
    precision: str = "fp32"
    model: str = "dinov2_vits14"
    weights: str | None = None
    batch_size: int = 1
    chosen_because: str = ""
    measured: dict = field(default_factory=dict)  # ms per image, speed-up, quality, machine
    # how its latency was measured: eager, "compile" (compile the patched model to match), or
    # "onnxruntime" / "openvino" (export it: `pagtm export --config`)
    runtime: str = "eager"

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps({"format": CONFIG_FORMAT, **asdict(self)}, indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TunedConfig":
        path = Path(path)
        if not path.is_file():
            raise InputError(f"--config {path}: no such file; write one with `pagtm tune`")
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"--config {path}: not JSON ({exc}); write one with `pagtm tune`") from None
        if not isinstance(raw, dict) or raw.get("format") != CONFIG_FORMAT:
            raise InputError(f"--config {path}: not a pagtm configuration (format {CONFIG_FORMAT!r}); write one with "
                             "`pagtm tune`")
        raw.pop("format")
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(raw) - known
        if unknown:
            raise InputError(f"--config {path}: unknown field(s) {', '.join(sorted(unknown))}")
        for name, value in raw.items():
            problem = _field_problem(name, value)
            if problem:
                raise InputError(f"--config {path}, field {name!r}: {value!r} {problem}; fix it, or write the file "
                                 "again with `pagtm tune`")
        cfg = cls(**raw)
        if cfg.method != "none":
            try:  # an unknown method or option, or a value out of range: named now
                merging.MergeConfig.from_options(cfg.method, cfg.r, **cfg.options)
            except (TypeError, ValueError, KeyError) as exc:
                raise InputError(f"--config {path}: {exc}") from None
        return cfg

    def apply(self, model: nn.Module, kernels=None) -> nn.Module:
        """Patch ``model`` as configured (the unreduced model: unpatched). The input side and
        precision are the caller's to use (``image_size``, ``precision``)."""
        merging.remove(model)
        if self.method != "none":
            merging.apply(model, self.method, self.r, kernels=kernels, **self.options)
        return model


# -- the whole search ----------------------------------------------------------------------

@dataclass
class TuneResult:
    points: list[Point]
    reference: Point
    choice: Point | None
    why: str
    evaluated: int
    quality_kind: str  # "Recall@1 (gem)" or "top-1 agreement (label-free)"

    @property
    def front(self) -> list[Point]:
        return pareto_front(self.points + [self.reference])

    def test_front(self) -> None:
        """Each point of the front (the choice among them) against the unreduced model: exact McNemar
        on the per-query hits of its quality, Holm-corrected over the front (one family)."""
        from .stats import holm, mcnemar_exact

        ref = self.reference.hits
        tested = [p for p in self.front if p is not self.reference and p.hits is not None and ref is not None]
        for p in tested:
            p.p = mcnemar_exact(ref, p.hits)
        for p, adjusted in zip(tested, holm([p.p for p in tested])):
            p.p_holm = adjusted

    def markdown(self) -> str:
        front = {id(p) for p in self.front}
        lines = [f"| configuration | ms/image | speed-up | GFLOPs | {self.quality_kind} | 95% CI | front | "
                 "vs unreduced: p (Holm) |", "|---|---|---|---|---|---|---|---|"]
        for p in sorted([self.reference] + self.points, key=lambda p: p.ms):
            q = "pruned" if p.quality is None else f"{p.quality:.1f}"
            ci = "" if p.ci95 is None else f"{p.ci95[0]:.1f}-{p.ci95[1]:.1f}"
            mark = "chosen" if p is self.choice else ("yes" if id(p) in front else "")
            test = "" if p.p is None else f"{p.p:.3g} ({p.p_holm:.3g}{', significant' if p.p_holm < 0.05 else ''})"
            lines.append(f"| {p.candidate.label} | {p.ms:.1f} | x{p.speedup:.2f} | {p.gflops:.1f} | {q} | {ci} | {mark} "
                         f"| {test} |")
        tested = [p for p in self.front if p.p is not None]
        if tested:
            lines += ["", f"Front against the unreduced model: exact McNemar on per-query hits, {len(tested)} tests, "
                          f"Holm-corrected; {sum(p.p_holm < 0.05 for p in tested)} significant at 0.05."]
        return "\n".join(lines)


def write(result: TuneResult, out: Path, config: TunedConfig | None, meta: dict) -> list[Path]:
    """tune.json (every point, the front, the choice, ``meta``: machine, command), tune.md and, where
    something was chosen, config.json in ``out``. A config.json there that pagtm did not write is
    refused, not replaced."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "config.json"
    if config is not None and target.exists():
        try:
            TunedConfig.load(target)
        except InputError:
            raise InputError(f"{target} exists and is not a configuration pagtm wrote; choose another --out") from None
    front = {id(p) for p in result.front}
    data = {**meta, "quality": result.quality_kind, "why": result.why, "evaluated": result.evaluated,
            "reference": result.reference.row(),
            "points": [{**p.row(), "front": id(p) in front, "chosen": p is result.choice} for p in result.points],
            "choice": None if result.choice is None else result.choice.row()}
    written = [out / "tune.json", out / "tune.md"]
    written[0].write_text(json.dumps(data, indent=2) + "\n")
    written[1].write_text(result.markdown() + "\n\n" + result.why + "\n")
    if config is not None:
        written.append(config.save(target))
    return written


def tune(model: nn.Module, quality: Callable[[Candidate], tuple[float, tuple[float, float] | None, float | None]],
         size: int, batch: int, budget_ms: float | None = None, max_drop: float | None = None,
         space: Space | None = None, repeats: int = 5, exhaustive: bool = False, kernels=None,
         latency_cache: Path | None = None, machine: str = "", progress=None,
         quality_kind: str = "Recall@1") -> TuneResult:
    """Search ``space`` for ``budget_ms`` or ``max_drop`` (module docstring). ``quality(candidate)`` returns
    (quality %, its 95% interval, descriptor drift or None); the unreduced model at ``size`` is
    the reference. ``latency_cache``: a JSON file of measured latencies for ``machine`` (resume)."""
    space = space or Space()
    host = find_host(model)
    patch = host.patch_size()
    depth = len(host.blocks())
    check_goal(budget_ms, max_drop)
    reference = Candidate("none", 0.0, size, "fp32")
    cands = [c for c in candidates(space, size, patch) if c != reference and _feasible(c, patch, depth)]
    cached = _read_latency(latency_cache, machine, batch)

    def measure(cs: Sequence[Candidate]) -> list[Point]:
        for c in [reference] + list(cs):
            if c.label in cached:
                if progress is not None and c != reference:
                    progress(c)
                continue
            (ms, sp, ref_ms), = measure_latency(model, [c], reference, batch, repeats, kernels=kernels).values()
            cached[c.label] = {"ms": ms, "speedup": sp, "reference_ms": ref_ms, "gflops": flops(model, c)}
            _write_latency(latency_cache, machine, batch, cached)  # after each: an interrupted search resumes here
            if progress is not None and c != reference:
                progress(c)
        # latency = the reference's median over the whole search / the paired speed-up: on a shared
        # machine the load drifts within seconds, and a paired ratio is what survives it
        ref_ms = statistics.median(v["reference_ms"] for v in cached.values())
        return [Point(c, ref_ms / (1.0 if c == reference else cached[c.label]["speedup"]),
                      1.0 if c == reference else cached[c.label]["speedup"], cached[c.label]["gflops"]) for c in cs]

    ref_point = measure([reference])[0]
    ref_point.speedup = 1.0  # by definition; its ms is the median of every pairing's reference
    points = measure(cands)
    evaluated = 0

    measured: dict[Candidate, tuple] = {}

    def evaluate(p: Point) -> None:  # a compiled or exported configuration has its eager twin's quality
        nonlocal evaluated
        twin = replace(p.candidate, runtime="eager")
        if twin not in measured:
            measured[twin] = quality(twin)
            evaluated += 1
        p.quality, p.ci95, p.drift, *rest = measured[twin]
        p.hits = rest[0] if rest else None

    def refine(pick: Point) -> list[Point]:
        c = pick.candidate
        near = [round(c.r + d, 6) for d in (-space.fine_step, space.fine_step)]
        new = [replace(c, r=r) for r in near if 0 < r < 1 and replace(c, r=r) not in {p.candidate for p in points}]
        return measure([n for n in new if _feasible(n, patch, depth)])

    pick, why, points = search(points, ref_point, evaluate, budget_ms, max_drop, exhaustive, refine)
    result = TuneResult(points, ref_point, pick, why, evaluated, quality_kind)
    result.test_front()
    return result


def _feasible(c: Candidate, patch: int, depth: int) -> bool:
    if c.method == "none":
        return True
    cfg = merging.MergeConfig.from_options(c.method, c.r, **dict(c.options))
    try:
        merging.check_feasible(cfg, (c.size // patch) ** 2, depth)
    except ValueError:
        return False
    return True


def _read_latency(path: Path | None, machine: str, batch: int) -> dict:
    if path is None or not Path(path).is_file():
        return {}
    try:
        raw = json.loads(Path(path).read_text())
    except json.JSONDecodeError:
        return {}
    table = raw.get(f"{machine} | batch {batch} | torch {torch.__version__}", {})
    return {k: v for k, v in table.items() if {"speedup", "reference_ms", "gflops"} <= set(v)}


def _write_latency(path: Path | None, machine: str, batch: int, table: dict) -> None:
    if path is None:
        return
    path = Path(path)
    raw = json.loads(path.read_text()) if path.is_file() else {}
    raw[f"{machine} | batch {batch} | torch {torch.__version__}"] = table
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(raw, indent=1))
    tmp.replace(path)


# -- quality on the user's images ----------------------------------------------------------

def recall_quality(model: nn.Module, dataset, setup, aggregator: str = "gem"):
    """``quality`` for :func:`tune` on a VPR dataset with ground truth: Recall@1 (%) of
    ``aggregator`` with its bootstrap interval, and the descriptors' drift from the unreduced model
    at the setup's size. One :class:`~pagtm.vpr.Evaluator` per (input side, precision), sharing
    pagtm's descriptor cache (a rerun evaluates nothing twice)."""
    from .evaluate import Evaluator
    from .stats import descriptor_drift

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
    from . import aggregators as aggs
    from .encode import DTYPES, encode_images
    from .stats import descriptor_drift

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


# -- from names to written files: what `pagtm tune` runs ----------------------------------------

TUNE_PRECISIONS = ("fp32", "bf16")  # what the CPU search runs (autocast bf16 where the CPU has it)


def default_precisions(env: dict) -> list[str]:
    """The precisions this CPU runs natively (``pagtm.bench.report.environment``) that tune searches."""
    return [p for p in env.get("native_precisions") or ["fp32"] if p in TUNE_PRECISIONS]


def run(model_name: str, weights: str | None, size: int, batch: int, *, data: str | None = None,
        images: str | Path | None = None, budget_ms: float | None = None, max_drop: float | None = None,
        space: Space | None = None, aggregator: str = "gem", repeats: int = 5, exhaustive: bool = False,
        limit: int | None = None, kernels=None, out: str | Path = "runs/tune", command: str = "",
        on_plan: Callable[[int, float, str], None] | None = None, progress=None
        ) -> tuple[TuneResult, TunedConfig | None, list[Path]]:
    """Load the model, measure quality on ``data`` (ground truth: Recall@1) or ``images`` (a folder,
    label-free), :func:`tune` and :func:`write` into ``out``. ``on_plan(configurations, estimated
    seconds of timing, machine)`` is called once before the timing starts; ``progress`` per
    configuration. Returns the result, the config written (None when nothing fits) and the paths."""
    from .. import models
    from ..bench.report import environment, machine_label
    from ..cache import cache_dir

    if (data is None) == (images is None):
        raise InputError("give --data (with ground truth) or --images (a folder, no labels)")
    check_goal(budget_ms, max_drop)
    env = environment()
    space = space or Space(precisions=default_precisions(env))
    bad = [p for p in space.precisions if p not in TUNE_PRECISIONS]
    if bad:
        raise InputError(f"--precisions {', '.join(bad)}: tune searches {' and '.join(TUNE_PRECISIONS)} on the CPU")
    machine = machine_label(env)
    model = models.load(model_name, weights).eval()
    if on_plan is not None:
        count = len(candidates(space, size, find_host(model).patch_size()))
        on_plan(count, timing_estimate(model, count, size, batch, repeats), machine)
    if data is not None:
        from .datasets import open_dataset
        from .download import resolve
        from .evaluate import Setup, model_id

        dataset = open_dataset(resolve(data)).subset(limit).require_matches(False)
        setup = Setup(aggregators=[aggregator], image_size=size, batch_size=8, model_id=model_id(model_name, weights),
                      cache_dir=cache_dir(), kernels=kernels, weights=weights)
        quality, kind = recall_quality(model, dataset, setup, aggregator), f"Recall@1 ({aggregator})"
    else:
        from .datasets import list_images

        files = list_images(Path(images))[:limit]
        quality = agreement_quality(model, files, size, 8, aggregator, kernels)
        kind = f"top-1 agreement ({aggregator}, label-free)"
    result = tune(model, quality, size, batch, budget_ms, max_drop, space, repeats, exhaustive, kernels,
                  Path(out) / "latency.json", machine, progress=progress, quality_kind=kind)
    config = None
    if result.choice is not None:
        c = result.choice.candidate
        config = TunedConfig(c.method, c.r, dict(c.options), c.size, c.precision, model_name, weights, batch,
                             result.why, {**result.choice.row(), "machine": machine}, runtime=c.runtime)
    meta = {"command": command, "env": env, "budget_ms": budget_ms, "max_drop": max_drop, "batch_size": batch}
    return result, config, write(result, Path(out), config, meta)
