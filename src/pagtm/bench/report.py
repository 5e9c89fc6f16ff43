"""Table III: FLOPs, throughput and tokens per layer for methods x r, as rows and Markdown."""

from __future__ import annotations

import dataclasses
import platform
import statistics
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from .. import merging
from ..merging.hosts import find_host
from .flops import count_flops
from ..kernels.cpu import cpu_info
from .runtimes import torch_runner
from .throughput import Config, Timing, peak_memory, time_configs


def tokens_per_layer(model: torch.nn.Module, cfg: Config, images: torch.Tensor) -> list[int]:
    """Patch tokens after every block for ``cfg`` (N in every block for no reduction)."""
    with cfg.patched(model), torch.inference_mode():
        feats = model.forward_features(cfg.inputs(images)[:1])
        ctx = merging.context(model)
        counts = list(ctx.state.tokens_per_layer) if ctx is not None and ctx.state is not None else None
    if counts is None:
        depth = len(find_host(model).blocks())
        counts = [feats["x_norm_patchtokens"].shape[1]] * depth
    return counts


@dataclass(frozen=True)
class Cost:
    """What one configuration costs per image (counted on ``x: [1, 3, H, W]``; no dtype enters)."""

    gflops: float
    paper_gmacs: float
    attention_gflops: float
    merge_gflops: float
    merge_gmacs: float
    paper_gmacs_backbone: float  # the paper's convention without the merge step
    tokens_per_layer: list[int]
    salad_head_gmacs: float | None = None  # the paper's SALAD row: the head on the kept tokens
    paper_gmacs_salad: float | None = None

    @classmethod
    def measure(cls, model: torch.nn.Module, cfg: Config, images: torch.Tensor,
                salad_head: Callable[[int, int], float] | None = None) -> "Cost":
        with cfg.patched(model):
            f = count_flops(model, cfg.inputs(images)[:1])
        tokens = tokens_per_layer(model, cfg, images)
        head = None if salad_head is None else salad_head(tokens[-1], _width(model))
        backbone = f.paper_gmacs(include_merge=False)
        return cls(f.gflops(), f.paper_gmacs(), f.attention / 1e9, f.merge / 1e9, f.merge_gmacs(), backbone, tokens,
                   head, None if head is None else backbone + head)


@dataclass(frozen=True)
class Latency:
    """One configuration's timings (milliseconds) from :func:`time_configs`."""

    cold_ms: float
    latency_ms: float  # the median
    latency_p50_ms: float
    latency_p90_ms: float
    latency_p99_ms: float
    latency_min_ms: float
    latency_max_ms: float
    images_per_s: float
    images_per_s_best: float
    latencies_ms: list[float]
    speedup_adjacent: float | None  # median of (baseline just before) / (this), when paired adjacently
    page_faults: float | None
    system_ms: float | None
    baseline_latencies_ms: list[float]
    peak_mem_mb: float | None

    @classmethod
    def of(cls, t: Timing, cold_s: float, peak_bytes: int | None) -> "Latency":
        lo, hi = t.spread
        p50, p90, p99 = (1000 * float(v) for v in np.percentile(t.seconds, [50, 90, 99]))
        return cls(1000 * cold_s, 1000 * t.median, p50, p90, p99, 1000 * lo, 1000 * hi, t.images_per_s, t.batch / lo,
                   [1000 * x for x in t.seconds], t.speedup_adjacent,
                   statistics.median(t.page_faults) if t.page_faults else None,
                   1000 * statistics.median(t.system_seconds) if t.system_seconds else None,
                   [1000 * x for x in t.baseline_seconds or []], None if peak_bytes is None else peak_bytes / 2**20)


@dataclass(frozen=True)
class Relative:
    """A row against the unreduced row of the same table (and ToMe at the same r)."""

    gflops_change_pct: float
    paper_gmacs_change_pct: float
    ideal_gain_pct: float  # the throughput gain the FLOPs alone would give
    paper_gmacs_salad_change_pct: float | None = None
    throughput_change_pct: float | None = None
    throughput_best_change_pct: float | None = None
    gain_vs_ideal: float | None = None
    gain_vs_ideal_best: float | None = None
    speedup_paired: float | None = None
    gain_vs_ideal_paired: float | None = None

    @classmethod
    def between(cls, cost: Cost, base: Cost, lat: Latency | None, base_lat: Latency | None) -> "Relative":
        ideal = base.gflops / cost.gflops - 1
        salad = (None if cost.paper_gmacs_salad is None or base.paper_gmacs_salad is None
                 else 100 * (cost.paper_gmacs_salad / base.paper_gmacs_salad - 1))
        out = cls(100 * (cost.gflops / base.gflops - 1), 100 * (cost.paper_gmacs / base.paper_gmacs - 1), 100 * ideal,
                  salad)
        if lat is None or base_lat is None:
            return out
        gain = lat.images_per_s / base_lat.images_per_s - 1
        best = lat.images_per_s_best / base_lat.images_per_s_best - 1
        # Each repeat times every config back to back, so per-repeat ratios cancel the slow drifts
        # of a shared machine; their median is the most stable estimate. With adjacent pairing (the
        # baseline timed right before each config) the pair is a second apart instead of a round of
        # configurations: tighter still.
        paired = lat.speedup_adjacent or statistics.median(
            b / c for b, c in zip(base_lat.latencies_ms, lat.latencies_ms))
        per_ideal = (lambda g: g / ideal if ideal > 0 else None)
        return dataclasses.replace(out, throughput_change_pct=100 * gain, throughput_best_change_pct=100 * best,
                                   gain_vs_ideal=per_ideal(gain), gain_vs_ideal_best=per_ideal(best),
                                   speedup_paired=paired, gain_vs_ideal_paired=per_ideal(paired - 1))


def vs_tome(lat: Latency, tome: Latency) -> float:
    """Speed relative to ToMe at the same r (1.0 = as fast): the ratio of the two paired speed-ups
    where pairs are adjacent, else the median of per-round latency ratios."""
    if lat.speedup_adjacent and tome.speedup_adjacent:
        return lat.speedup_adjacent / tome.speedup_adjacent
    return statistics.median(c / t for c, t in zip(tome.latencies_ms, lat.latencies_ms))


_SALAD = ("salad_head_gmacs", "paper_gmacs_salad", "paper_gmacs_salad_change_pct")
_TIMED = ("throughput_change_pct", "throughput_best_change_pct", "gain_vs_ideal", "gain_vs_ideal_best",
          "speedup_paired", "gain_vs_ideal_paired")


def _fields(part: "Cost | Relative") -> dict:
    """A builder's fields for the row; a group that does not apply (no SALAD head, untimed) left out."""
    out = dataclasses.asdict(part)
    for group in (_SALAD, _TIMED):
        if all(out.get(k) is None for k in group):
            for k in group:
                out.pop(k, None)
    return out


def bench(model: torch.nn.Module, configs: list[Config], images: torch.Tensor, repeats: int = 5,
          measure_time: bool = True, autocast_dtype: torch.dtype | None = None,
          runners: dict | None = None, salad_head: Callable[[int, int], float] | None = None,
          backbones: dict[str, torch.nn.Module] | None = None) -> list[dict]:
    """One row per config: its :class:`Cost`, :class:`Latency` (when timed) and :class:`Relative`
    to the unreduced row, as one flat dict (the JSON's keys).
    ``backbones``: architecture -> model, for the configs that run another (smaller) backbone.
    ``salad_head``: GMACs of SALAD's head for (patch tokens, channels), for the paper's SALAD row
    (:func:`pagtm.vpr.aggregators.salad_head_gmacs`)."""
    backbones = backbones or {}

    def model_of(cfg: Config) -> torch.nn.Module:
        return backbones[cfg.backbone] if cfg.backbone else model

    costs = [Cost.measure(model_of(cfg), cfg, images, salad_head) for cfg in configs]
    lats: list[Latency | None] = [None] * len(configs)
    if measure_time:
        cold: dict[str, float] = {}
        runners = dict(runners or {})
        for cfg in configs:  # another backbone runs as its own callable (``model`` is patched per turn)
            if cfg.backbone and cfg.label not in runners:
                runners[cfg.label] = torch_runner(model_of(cfg), cfg.inputs(images), autocast_dtype)
        timings = time_configs(model, configs, images, repeats=repeats, autocast_dtype=autocast_dtype,
                               runners=runners, cold=cold)
        lats = [Latency.of(timings[cfg.label], cold[cfg.label], peak_memory(model_of(cfg), cfg, cfg.inputs(images)))
                for cfg in configs]
    b = next((i for i, cfg in enumerate(configs) if cfg.method == "none" or cfg.r == 0), None)
    tome = {cfg.r: lat for cfg, lat in zip(configs, lats) if cfg.label == f"tome@{cfg.r:g}" and lat is not None}
    rows = []
    for cfg, cost, lat in zip(configs, costs, lats):
        row = {"method": cfg.method, "r": cfg.r, "label": cfg.label, "options": cfg.options,
               "image_size": cfg.size or images.shape[-1], "kernels": cfg.kernels, "variant": cfg.variant,
               "backbone": cfg.backbone, **_fields(cost)}
        if lat is not None:
            row.update(dataclasses.asdict(lat))
        if b is not None:
            row.update(_fields(Relative.between(cost, costs[b], lat, lats[b])))
            if lat is not None and cfg.r in tome:
                row["vs_tome_paired"] = vs_tome(lat, tome[cfg.r])
        rows.append(row)
    return rows


def _width(model: torch.nn.Module) -> int:
    """Channel width C of the ViT in ``model``."""
    from ..merging import find_vit

    return int(find_vit(model).cls_token.shape[-1])


def _pct(v: float | None) -> str:
    return "-" if v is None or abs(v) < 1e-9 else f"{v:+.1f}%"


def _faults(n: float | None) -> str:
    return "-" if n is None else f"{n / 1000:.1f}k" if n >= 1000 else f"{n:.0f}"


def markdown_table(rows: list[dict]) -> str:
    timed = "images_per_s" in rows[0]
    head = "| Method | r | GMACs, paper conv. | GFLOPs, full | Patch tokens, last block |"
    sep = "|---|---|---|---|---|"
    if timed:
        head += (" Latency ms, median (min-max) | p90 / p99 ms | First forward ms | Imgs/s, median | Speed-up, paired | "
                 "Gain / ideal gain | vs ToMe | Page faults / forward |")
        sep += "---|---|---|---|---|---|---|---|"
    lines = [head, sep]
    for r in rows:
        name = r["label"].split("@")[0] + ("".join(" " + o for o in r["label"].split(",")[1:]))
        line = (f"| {name} | {r['r']:g} | {r['paper_gmacs']:.2f} ({_pct(r.get('paper_gmacs_change_pct'))}) | "
                f"{r['gflops']:.2f} ({_pct(r.get('gflops_change_pct'))}) | {r['tokens_per_layer'][-1]} |")
        if timed:
            g, sp, vt = r.get("gain_vs_ideal_paired"), r.get("speedup_paired"), r.get("vs_tome_paired")
            line += (f" {r['latency_ms']:.0f} ({r['latency_min_ms']:.0f}-{r['latency_max_ms']:.0f}) | "
                     f"{r['latency_p90_ms']:.0f} / {r['latency_p99_ms']:.0f} | {r['cold_ms']:.0f} | "
                     f"{r['images_per_s']:.2f} ({_pct(r.get('throughput_change_pct'))}) | "
                     f"{'-' if sp is None or g is None else f'x{sp:.3f}'} | {'-' if g is None else f'{100 * g:.0f}%'} | "
                     f"{'-' if vt is None else f'{100 * vt:.0f}%'} | {_faults(r.get('page_faults'))} |")
        lines.append(line)
    return "\n".join(lines)


def environment() -> dict:
    from .. import __version__

    cpu = cpu_info()
    return {"pagtm": __version__, "torch": torch.__version__, "threads": torch.get_num_threads(), "machine": platform.machine(),
            "processor": platform.processor() or platform.platform(),
            "cpu": cpu.summary(), "cpu_flags": {"isa": cpu.isa, "amx_bf16": cpu.amx_bf16, "amx_fp16": cpu.amx_fp16,
                                                "avx512_bf16": cpu.avx512_bf16},
            "cpu_model": cpu.model, "native_precisions": cpu.native_precisions(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def machine_label(env: dict) -> str:
    """Where a table ran, for its title: the GPU, or the CPU with what it runs natively."""
    return env.get("cuda") or env.get("cpu") or env["processor"]
