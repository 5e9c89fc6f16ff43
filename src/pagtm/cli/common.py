"""What several commands share: the command line as typed, a tuned config's settings, the
emulated-precision warning and the note of files written."""

from __future__ import annotations

import sys
from pathlib import Path

import click


def command_line() -> str:
    """The command as the user typed it (program name without its install path)."""
    return " ".join(["pagtm"] + sys.argv[1:])


def from_config(path, kw: dict) -> tuple[str, float, dict]:
    """(method, r, options) of a `pagtm tune` config; its input size, precision, model and weights
    are put in ``kw`` (each named on stderr), replacing the command's. Its quality was measured in
    eager torch whatever its runtime, so only ``pagtm bench`` follows the runtime (:func:`tuned_runtime`)."""
    from ..vpr.tune import TunedConfig

    cfg = TunedConfig.load(path)
    kw.update(image_size=cfg.image_size, dtype=cfg.precision, model_name=cfg.model, weights=cfg.weights)
    opts = "".join(f" {k}={v}" for k, v in cfg.options.items())
    click.echo(f"--config {path}: {cfg.method} r={cfg.r:g}{opts} at {cfg.image_size}px, {cfg.precision}, "
               f"{cfg.runtime}, {cfg.model}" + (f" ({cfg.weights})" if cfg.weights else ""), err=True)
    return cfg.method, cfg.r, dict(cfg.options)


def tuned_runtime(path) -> str:
    """The runtime a `pagtm tune` config's latency was measured in: "eager", "compile",
    "onnxruntime" or "openvino"."""
    from ..vpr.tune import TunedConfig

    return TunedConfig.load(path).runtime


def warn_emulated(device, dtype: str, runtime: str = "torch") -> None:
    """Say so when the asked precision is emulated on this CPU (slower than fp32, not faster)."""
    from ..bench.machine import emulation_warning
    from ..vpr.encode import DTYPES, weight_dtype

    # the activations' dtype, as the evaluator derives it: autocast's, else the weights'
    warning = emulation_warning(device, DTYPES.get(dtype) or weight_dtype(dtype))
    if warning and runtime == "openvino":
        warning += ("; OpenVINO's emulated bf16 is far slower still (ViT-S/14, batch 8: about 46x its fp32 "
                    "on an AVX512 Xeon without AMX, docs/reports/deployment.md)")
    if warning:
        click.echo(f"warning: {warning}", err=True)


def echo_written(paths) -> None:
    for path in paths:
        click.echo(f"wrote {Path(path)}", err=True)
