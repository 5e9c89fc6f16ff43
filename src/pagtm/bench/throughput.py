"""Throughput, latency and peak memory of token-reduction configurations, measured fairly:
all configurations interleaved in every repeat, warm-up excluded, median and spread reported."""

from __future__ import annotations

import math
import os
import statistics
import time
from dataclasses import dataclass, field

import torch

from .. import merging
from .allocator import KernelTime


# oneDNN keeps 1024 built matmul/conv kernels by default. A benchmark interleaves many
# configurations (each a dozen token counts, several ops per block); if they ever outgrew the
# cache every forward would rebuild kernels, which a single deployed configuration never does.
# A precaution: on this CPU runs with and without it differed by no more than run-to-run noise.
ONEDNN_CACHE_CAPACITY = "8192"


def keep_kernels_cached() -> None:
    """Raise oneDNN's kernel (primitive) cache for interleaved benchmarks; a user's value wins.
    Takes effect if called before the process runs its first oneDNN op."""
    os.environ.setdefault("ONEDNN_PRIMITIVE_CACHE_CAPACITY", ONEDNN_CACHE_CAPACITY)


# The equal-compute rows: the unreduced model at the smaller input (``size``) of r's FLOPs, and
# the next smaller DINOv2 (``backbone``), unreduced at the full input.
RESIZE = "resize"
BACKBONE = "backbone"


@dataclass
class Config:
    method: str  # "none", a registered method, or RESIZE
    r: float
    options: dict = field(default_factory=dict)
    size: int | None = None  # the input side where it is not the benchmark's (RESIZE rows)
    backbone: str | None = None  # the architecture of a BACKBONE row (a smaller DINOv2, run unreduced)
    # the kernel request of this row (pagtm.kernels.resolve: a path name, a dict of steps, or None
    # for the default) and its name in tables where it is not the default (e.g. "unfused")
    kernels: str | dict | None = None
    variant: str = ""

    @property
    def label(self) -> str:
        if self.method == "none":
            return "none"
        if self.method == RESIZE:
            return f"resize@{self.r:g},{self.size}px"
        if self.method == BACKBONE:
            return f"backbone {self.backbone}"
        extra = "".join(f",{k}={v}" for k, v in sorted(self.options.items()))
        return f"{self.method}@{self.r:g}{extra}" + (f",{self.variant}" if self.variant else "")

    def inputs(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` [B, 3, H, W], or seeded noise of this config's ``size`` [B, 3, size, size]."""
        if self.size is None or self.size == images.shape[-1]:
            return images
        g = torch.Generator().manual_seed(self.size)
        x = torch.randn(images.shape[0], 3, self.size, self.size, generator=g)
        return x.to(device=images.device, dtype=images.dtype)

    @property
    def unreduced(self) -> bool:
        """The model runs unpatched: no method, r = 0, the unreduced model at a smaller input, or a
        smaller backbone."""
        return self.method in ("none", RESIZE, BACKBONE) or self.r == 0

    def patched(self, model: torch.nn.Module):
        """``with cfg.patched(model):`` this configuration, restored afterwards."""
        return merging.patched(model, "none" if self.unreduced else self.method, self.r, kernels=self.kernels,
                               **self.options)

    def apply(self, model: torch.nn.Module) -> None:
        if self.unreduced:
            merging.remove(model)
        else:
            merging.apply(model, self.method, self.r, kernels=self.kernels, **self.options)


MIN_INTERVAL_VALUES = 6  # the fewest values whose extremes bound the median at 95% (96.9%)


def median_interval(values: list[float], level: float = 0.95) -> tuple[float, float]:
    """Distribution-free interval of the median of ``values`` [N] at confidence ``level``: the
    order statistics whose ranks the binomial(N, 1/2) puts at the tails (no assumption on the
    shape of the distribution, only that the values are independent draws)."""
    n = len(values)
    if n < MIN_INTERVAL_VALUES:
        raise ValueError(f"a median interval needs at least {MIN_INTERVAL_VALUES} values, got {n}: "
                         "time more repeats")
    xs = sorted(values)
    tail, k, cdf = (1 - level) / 2, 0, 1 / 2 ** n  # cdf: P(Bin(n, 1/2) <= k)
    while cdf <= tail:
        k += 1  # P(Bin(n, 1/2) <= k - 1) <= tail: the k-th smallest value bounds the median from below
        cdf += math.comb(n, k) / 2 ** n
    if k == 0:
        raise ValueError(f"{n} values cannot bound the median at {level:.0%}: time more repeats")
    return xs[k - 1], xs[n - k]


def median_interval_or_none(values: list[float], level: float = 0.95) -> tuple[float, float] | None:
    """:func:`median_interval`, or None for fewer than 6 values (a table prints "-" there)."""
    return median_interval(values, level) if len(values) >= MIN_INTERVAL_VALUES else None


@dataclass
class Timing:
    seconds: list[float]
    batch: int
    baseline_seconds: list[float] | None = None  # the baseline timed right before each of ``seconds``
    page_faults: list[int] | None = None  # minor page faults of the process during each of ``seconds``
    system_seconds: list[float] | None = None  # kernel CPU time (all threads) during each of ``seconds``

    @property
    def speedup_adjacent(self) -> float | None:
        """Median over repeats of baseline / this, each pair timed back to back (None without)."""
        if not self.baseline_seconds:
            return None
        return statistics.median(self.ratios_adjacent)

    @property
    def ratios_adjacent(self) -> list[float]:
        """baseline / this for each repeat, each pair timed back to back (empty without)."""
        return [b / s for b, s in zip(self.baseline_seconds or [], self.seconds)]

    def speedup_interval(self, level: float = 0.95) -> tuple[float, float] | None:
        """Distribution-free ``level`` interval of ``speedup_adjacent`` (None without a baseline or
        with fewer than 6 repeats)."""
        return median_interval_or_none(self.ratios_adjacent, level)

    @property
    def median(self) -> float:
        return statistics.median(self.seconds)

    @property
    def spread(self) -> tuple[float, float]:
        """(min, max) latency over the repeats."""
        return min(self.seconds), max(self.seconds)

    @property
    def images_per_s(self) -> float:
        return self.batch / self.median


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@torch.inference_mode()
def time_configs(model: torch.nn.Module, configs: list[Config], images: torch.Tensor, repeats: int = 5,
                 warmup: int = 1, autocast_dtype: torch.dtype | None = None,
                 runners: dict | None = None, cold: dict | None = None,
                 paired: bool = True) -> dict[str, Timing]:
    """Latency of ``model.forward_features(images)`` per config, interleaved over repeats: every
    repeat runs each config once, so slow drifts of the machine hit all configs alike.

    runners: label -> a callable running one forward some other way (an exported model in
    ONNX Runtime or OpenVINO, a compiled model); then ``model`` is not called for that label.
    cold: if a dict, receives label -> seconds of the very first forward (before warm-up).
    The warm-up of a config runs its whole forward, so it covers every token count it meets.
    paired: time the first config (the baseline) again right before each other config's turn
    (see :func:`time_callables`).
    """
    device = images.device

    def forward(x: torch.Tensor):
        def run():
            with torch.autocast(device.type, dtype=autocast_dtype or torch.float32, enabled=autocast_dtype is not None):
                return model.forward_features(x)
        return run

    runners = runners or {}
    # each config's kernels are in its patch; a config with its own input size runs on its own images
    calls = {c.label: runners.get(c.label) or forward(c.inputs(images)) for c in configs}
    # the shared model is patched for each config right before its (untimed) turn
    prepare = {c.label: (lambda c=c: c.apply(model)) for c in configs if c.label not in runners}
    baseline = configs[0].label if paired and configs else None
    timings, first = time_callables(calls, images.shape[0], repeats, warmup, lambda: _sync(device), prepare, baseline)
    merging.remove(model)
    if cold is not None:
        cold.update(first)
    return timings


@torch.inference_mode()
def peak_memory(model: torch.nn.Module, cfg: Config, images: torch.Tensor) -> int | None:
    """Peak bytes allocated during one forward on CUDA (None on CPU, where torch keeps no
    allocator statistics; ``benchmarks/memory_cpu.py`` measures peak RSS per process instead)."""
    if images.device.type != "cuda":
        return None
    with cfg.patched(model):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        model.forward_features(images)
        torch.cuda.synchronize()
    return torch.cuda.max_memory_allocated() - base


def time_callables(runners: dict, batch: int, repeats: int = 5, warmup: int = 1,
                   sync=lambda: None, prepare: dict | None = None,
                   baseline: str | None = None) -> tuple[dict[str, Timing], dict[str, float]]:
    """Interleaved timing of label -> zero-argument callables (one forward each): every repeat
    runs each once, back to back. ``prepare[label]``, if given, runs untimed before each turn.
    The first call of each is timed apart (cold) and is its warm-up, with ``warmup - 1`` more.

    baseline: a label timed again right before every other label's timed call; each Timing then
    carries those adjacent baseline times (``baseline_seconds``), so a speed-up can be paired
    over about a second instead of a whole round of configurations: on a shared machine the
    load changes faster than a round of a dozen configurations takes.
    Returns (timings, seconds of each one's very first call)."""
    times: dict[str, list[float]] = {label: [] for label in runners}
    adjacent: dict[str, list[float]] = {label: [] for label in runners}
    kernel: dict[str, list[KernelTime]] = {label: [] for label in runners}
    cold: dict[str, float] = {}
    prepare = prepare or {}

    def timed(label: str, record: bool = False) -> float:
        if label in prepare:
            prepare[label]()
        sync()
        with KernelTime() as k:
            start = time.perf_counter()
            runners[label]()
            sync()
            seconds = time.perf_counter() - start
        if record:
            kernel[label].append(k)
        return seconds

    for rep in range(repeats):
        for label in runners:
            if rep == 0:
                cold[label] = timed(label)
                for _ in range(warmup - 1):
                    runners[label]()
            if baseline is not None and label != baseline:
                adjacent[label].append(timed(baseline))
            times[label].append(timed(label, record=True))
    return {label: Timing(ts, batch, adjacent[label] or None, [k.minor_faults for k in kernel[label]],
                          [k.system_s for k in kernel[label]]) for label, ts in times.items()}, cold
