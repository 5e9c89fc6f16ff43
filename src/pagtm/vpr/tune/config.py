"""The chosen configuration as ``config.json`` (read by ``--config`` and ``pagtm.apply(config=)``),
and the files a search writes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from torch import nn

from ... import merging
from ...errors import InputError
from .results import TuneResult
from .space import RUNTIMES

CONFIG_FORMAT = "pagtm-config/1"


# -- the written configuration -------------------------------------------------------------

def _field_problem(name: str, value) -> str | None:
    """Why ``value`` cannot be the config field ``name`` (its type and range), or None."""
    from ...models import MODEL_CONFIGS
    from ..encode import PRECISIONS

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
