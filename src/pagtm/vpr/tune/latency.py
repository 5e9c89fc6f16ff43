"""Latency of candidates on this machine, paired against the unreduced model, cached per machine.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch import nn

from ... import merging
from ...errors import InputError
from .space import Candidate, EXPORTED


# -- measuring on this machine -------------------------------------------------------------

def _forward(model: nn.Module, cand: Candidate, batch: int, device, kernels=None) -> Callable[[], object]:
    """One forward of ``cand`` on seeded noise; a compiled candidate gets its own patched copy of
    ``model`` and graph, an exported one its checked ONNX session (:func:`_exported_forward`),
    both built here, so that is not timed."""
    from ..encode import DTYPES

    x = torch.randn(batch, 3, cand.size, cand.size, generator=torch.Generator().manual_seed(0)).to(device)
    amp = DTYPES[cand.precision]
    if cand.runtime in EXPORTED:
        return _exported_forward(model, cand, x, kernels)
    if cand.runtime == "compile":
        from ...bench.runtimes import compiled_runner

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

    from ...bench.runtimes import EXPORT_TOLERANCE, export_onnx, exported_difference, session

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
    from ...bench.throughput import time_callables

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
    from ...bench.flops import count_flops

    device = next(model.parameters()).device
    with merging.patched(model, c.method, c.r, **dict(c.options)):
        return count_flops(model, torch.zeros(1, 3, c.size, c.size, device=device)).gflops()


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
