"""Backbone precisions by name: what every command's ``--dtype`` and a tuned config take."""

from __future__ import annotations

import torch

# Backbone precision by name: the autocast dtype ("bf16": torch.autocast, the weights stay
# float32), and the weights' dtype ("bf16-weights": the model cast with model.to(torch.bfloat16)).
DTYPES: dict[str, torch.dtype | None] = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16,
                                         "bf16-weights": None}
# "fp64": the whole backbone and its merges in float64 (a model cast with model.double()), the
# reference that shows what float32 rounding changes (benchmarks/precision_spread.py); not a
# deployment precision, so no command offers it
DTYPES["fp64"] = None
WEIGHT_DTYPES: dict[str, torch.dtype] = {"bf16-weights": torch.bfloat16, "fp64": torch.float64}
PRECISIONS = ("fp32", "bf16", "fp16", "bf16-weights")  # what the commands and a tuned config take


def weight_dtype(precision: str) -> torch.dtype:
    """The parameter dtype a backbone must have for ``precision`` (float32 but for "*-weights")."""
    return WEIGHT_DTYPES.get(precision, torch.float32)
