"""Table III: FLOPs, throughput and tokens per layer for methods x r, as rows and Markdown."""

from __future__ import annotations

import platform
from collections.abc import Callable
import statistics

import numpy as np
import torch

from .. import merging
from ..merging.hosts import find_host
from .flops import count_flops
from ..kernels.cpu import cpu_info
from .runtimes import torch_runner
from .throughput import Config, peak_memory, time_configs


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


def bench(model: torch.nn.Module, configs: list[Config], images: torch.Tensor, repeats: int = 5,
          measure_time: bool = True, autocast_dtype: torch.dtype | None = None,
          runners: dict | None = None, salad_head: Callable[[int, int], float] | None = None,
          backbones: dict[str, torch.nn.Module] | None = None) -> list[dict]:
    """One row per config with FLOPs (full and paper convention), tokens, latency, throughput.
    ``backbones``: architecture -> model, for the configs that run another (smaller) backbone.
    ``salad_head``: GMACs of SALAD's head for (patch tokens, channels), for the paper's SALAD row
    (:func:`pagtm.vpr.aggregators.salad_head_gmacs`)."""
    rows = []
    backbones = backbones or {}

    def model_of(cfg: Config) -> torch.nn.Module:
        return backbones[cfg.backbone] if cfg.backbone else model

    for cfg in configs:
        with cfg.patched(model_of(cfg)):
            f = count_flops(model_of(cfg), cfg.inputs(images)[:1])  # FLOPs do not depend on the dtype
        rows.append({
            "method": cfg.method, "r": cfg.r, "label": cfg.label, "options": cfg.options,
            "image_size": cfg.size or images.shape[-1],
            "kernels": cfg.kernels, "variant": cfg.variant,
            "gflops": f.gflops(), "paper_gmacs": f.paper_gmacs(),
            "attention_gflops": f.attention / 1e9, "merge_gflops": f.merge / 1e9,
            "merge_gmacs": f.merge_gmacs(), "paper_gmacs_backbone": f.paper_gmacs(include_merge=False),
            "tokens_per_layer": tokens_per_layer(model_of(cfg), cfg, images), "backbone": cfg.backbone,
        })
        if salad_head is not None:  # the paper's SALAD row: backbone without the merge step + head on the kept tokens
            head = salad_head(rows[-1]["tokens_per_layer"][-1], _width(model_of(cfg)))
            rows[-1].update({"salad_head_gmacs": head, "paper_gmacs_salad": rows[-1]["paper_gmacs_backbone"] + head})
    if measure_time:
        cold: dict[str, float] = {}
        runners = dict(runners or {})
        for cfg in configs:  # another backbone runs as its own callable (``model`` is patched per turn)
            if cfg.backbone and cfg.label not in runners:
                runners[cfg.label] = torch_runner(model_of(cfg), cfg.inputs(images), autocast_dtype)
        timings = time_configs(model, configs, images, repeats=repeats, autocast_dtype=autocast_dtype,
                               runners=runners, cold=cold)
        for row, cfg in zip(rows, configs):
            t = timings[cfg.label]
            lo, hi = t.spread
            p50, p90, p99 = (1000 * float(v) for v in np.percentile(t.seconds, [50, 90, 99]))
            row.update({"cold_ms": 1000 * cold[cfg.label],
                        "latency_ms": 1000 * t.median, "latency_p50_ms": p50, "latency_p90_ms": p90,
                        "latency_p99_ms": p99, "latency_min_ms": 1000 * lo, "latency_max_ms": 1000 * hi,
                        "images_per_s": t.images_per_s, "images_per_s_best": t.batch / lo,
                        "latencies_ms": [1000 * x for x in t.seconds], "peak_mem_mb": None,
                        "speedup_adjacent": t.speedup_adjacent,
                        "page_faults": statistics.median(t.page_faults) if t.page_faults else None,
                        "system_ms": 1000 * statistics.median(t.system_seconds) if t.system_seconds else None,
                        "baseline_latencies_ms": [1000 * x for x in t.baseline_seconds or []]})
            mem = peak_memory(model_of(cfg), cfg, cfg.inputs(images))
            row["peak_mem_mb"] = None if mem is None else mem / 2**20
    base = next((r for r in rows if r["method"] == "none" or r["r"] == 0), None)
    if base is not None:
        for row in rows:
            row["gflops_change_pct"] = 100 * (row["gflops"] / base["gflops"] - 1)
            row["paper_gmacs_change_pct"] = 100 * (row["paper_gmacs"] / base["paper_gmacs"] - 1)
            if "paper_gmacs_salad" in row:
                row["paper_gmacs_salad_change_pct"] = 100 * (row["paper_gmacs_salad"] / base["paper_gmacs_salad"] - 1)
            ideal = base["gflops"] / row["gflops"] - 1
            row["ideal_gain_pct"] = 100 * ideal
            if "images_per_s" in row:
                gain = row["images_per_s"] / base["images_per_s"] - 1
                best = row["images_per_s_best"] / base["images_per_s_best"] - 1
                row["throughput_change_pct"] = 100 * gain
                row["throughput_best_change_pct"] = 100 * best
                row["gain_vs_ideal"] = gain / ideal if ideal > 0 else None
                row["gain_vs_ideal_best"] = best / ideal if ideal > 0 else None
                # Each repeat times every config back to back, so per-repeat ratios cancel the
                # slow drifts of a shared machine; their median is the most stable estimate.
                # With adjacent pairing (the baseline timed right before each config) the pair is
                # a second apart instead of a round of configurations: tighter still.
                paired = row.get("speedup_adjacent") or statistics.median(
                    b / c for b, c in zip(base["latencies_ms"], row["latencies_ms"]))
                row["speedup_paired"] = paired
                row["gain_vs_ideal_paired"] = (paired - 1) / ideal if ideal > 0 else None
        tome = {r["r"]: r for r in rows if r["label"] == f"tome@{r['r']:g}" and "latencies_ms" in r}
        for row in rows:
            ref = tome.get(row["r"])
            if ref is not None and "latencies_ms" in row:
                # throughput relative to ToMe at the same r (1.0 = as fast as ToMe): the ratio of
                # the two paired speed-ups where pairs are adjacent, else per-round latencies
                if row.get("speedup_adjacent") and ref.get("speedup_adjacent"):
                    row["vs_tome_paired"] = row["speedup_adjacent"] / ref["speedup_adjacent"]
                else:
                    row["vs_tome_paired"] = statistics.median(c / t for c, t in zip(ref["latencies_ms"], row["latencies_ms"]))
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
