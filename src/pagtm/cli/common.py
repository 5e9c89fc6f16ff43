"""What several commands share: the command line as typed, a tuned config's settings, the
emulated-precision warning and the note of files written."""

from __future__ import annotations

import sys
from pathlib import Path

import click


def command_line() -> str:
    """The command as the user typed it (program name without its install path)."""
    return " ".join(["pagtm"] + sys.argv[1:])


# the command's parameters a config sets, and the config field each compares with (None: any value given)
_CONFIG_SETS = {"method": "method", "r": "r", "opts": "options", "image_size": "image_size", "dtype": "precision",
                "model_name": "model", "weights": "weights", "methods": None, "rs": None,
                "schedule_names": None, "stages": None}


def _explicit(ctx: click.Context, name: str) -> bool:
    from click.core import ParameterSource

    return ctx.get_parameter_source(name) in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)


def check_against_config(cfg, path) -> None:
    """Refuse options typed beside ``--config`` that disagree with what the config sets, naming both
    (the same value typed again is fine)."""
    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return
    clashes = []
    for name, field in _CONFIG_SETS.items():
        if name not in ctx.params or not _explicit(ctx, name):
            continue
        given = ctx.params[name]
        if field is not None and given == getattr(cfg, field):
            continue
        option = next(p for p in ctx.command.params if p.name == name).opts[0]
        shown = ",".join(map(str, given)) if isinstance(given, (list, tuple)) else given
        wanted = f"the config's {getattr(cfg, field)!r}" if field else "what the config sets"
        clashes.append(f"{option} {shown} (against {wanted})")
    if clashes:
        raise click.BadParameter(f"{path} sets the configuration, and " + "; ".join(clashes) + " disagree: drop "
                                 "those options, or drop --config", param_hint="--config")


def from_config(path, kw: dict) -> tuple[str, float, dict]:
    """(method, r, options) of a `pagtm tune` config; its input size, precision, model and weights
    are put in ``kw`` (each named on stderr). Options typed beside it must agree with it
    (:func:`check_against_config`). Its quality was measured in eager torch whatever its runtime,
    so only ``pagtm bench`` follows the runtime (:func:`tuned_runtime`)."""
    from ..vpr.tune import TunedConfig

    cfg = TunedConfig.load(path)
    check_against_config(cfg, path)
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
    from ..kernels.cpu import emulation_warning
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
