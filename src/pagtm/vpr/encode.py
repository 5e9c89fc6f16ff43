"""Images -> descriptors for several aggregators in one backbone pass."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from ..models import preprocess
from .tokens import TokenSet, encode_tokens


def load_batches(paths: Sequence[Path], size: int, batch_size: int) -> Iterator[torch.Tensor]:
    """Pre-processed image batches [b, 3, size, size]; an unreadable file is named in the error."""
    batch = []
    for path in paths:
        batch.append(preprocess(path, size=size))  # an unusable file raises ImageError naming it
        if len(batch) == batch_size:
            yield torch.stack(batch)
            batch = []
    if batch:
        yield torch.stack(batch)


# Backbone precision by name: the autocast dtype ("bf16": torch.autocast, the weights stay
# float32), and the weights' dtype ("bf16-weights": the model cast with model.to(torch.bfloat16)).
DTYPES: dict[str, torch.dtype | None] = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16,
                                         "bf16-weights": None}
WEIGHT_DTYPES: dict[str, torch.dtype] = {"bf16-weights": torch.bfloat16}


def weight_dtype(precision: str) -> torch.dtype:
    """The parameter dtype a backbone must have for ``precision`` (float32 but for "*-weights")."""
    return WEIGHT_DTYPES.get(precision, torch.float32)


def encode_batch(model: nn.Module, images: torch.Tensor, autocast_dtype: torch.dtype | None = None) -> TokenSet:
    """The float32 TokenSet of one batch, the backbone run under ``torch.autocast`` in
    ``autocast_dtype`` when given (bf16 on AMX CPUs). A model cast to a reduced precision
    (``model.to(torch.bfloat16)``) gets the images in its dtype. Call inside ``torch.inference_mode()``."""
    param = next(model.parameters())
    device_type = param.device.type
    if param.dtype != images.dtype and param.dtype.is_floating_point:
        images = images.to(param.dtype)
    with torch.autocast(device_type, dtype=autocast_dtype or torch.float32, enabled=autocast_dtype is not None):
        tokens: TokenSet = encode_tokens(model, images)
    return tokens.to_float()


def encode_images(
    model: nn.Module,
    paths: Sequence[Path],
    aggregators: Mapping[str, nn.Module],
    size: int = 322,
    batch_size: int = 8,
    desc: str = "encoding",
    on_tokens=None,
    autocast_dtype: torch.dtype | None = None,
) -> dict[str, np.ndarray]:
    """Descriptors [len(paths), D] for every aggregator, the backbone run once per batch.

    on_tokens: optional callback receiving every TokenSet (e.g. to collect VLAD training tokens).
    autocast_dtype: run the backbone under ``torch.autocast`` in this dtype (bf16 on AMX CPUs);
    aggregators always see float32 tokens.
    """
    out: dict[str, list[np.ndarray]] = {name: [] for name in aggregators}
    batches = load_batches(paths, size, batch_size)
    total = (len(paths) + batch_size - 1) // batch_size
    with torch.inference_mode():
        for images in tqdm(batches, total=total, desc=desc, unit="batch", leave=False):
            tokens = encode_batch(model, images, autocast_dtype)
            if on_tokens is not None:
                on_tokens(tokens)
            for name, agg in aggregators.items():
                out[name].append(agg(tokens).float().cpu().numpy())
    return {name: np.concatenate(parts) for name, parts in out.items()}
