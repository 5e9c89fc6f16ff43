"""Images -> descriptors for several aggregators in one backbone pass."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import nn
from tqdm.auto import tqdm

from ..models import preprocess
from .tokens import TokenSet, encode_tokens


def load_batches(paths: Sequence[Path], size: int, batch_size: int) -> Iterator[torch.Tensor]:
    """Pre-processed image batches [b, 3, size, size]; an unreadable file is named in the error."""
    batch = []
    for path in paths:
        try:
            with Image.open(path) as img:
                batch.append(preprocess(img, size=size))
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot read image {path}: {exc}") from exc
        if len(batch) == batch_size:
            yield torch.stack(batch)
            batch = []
    if batch:
        yield torch.stack(batch)


def encode_images(
    model: nn.Module,
    paths: Sequence[Path],
    aggregators: Mapping[str, nn.Module],
    size: int = 322,
    batch_size: int = 8,
    desc: str = "encoding",
    on_tokens=None,
) -> dict[str, np.ndarray]:
    """Descriptors [len(paths), D] for every aggregator, the backbone run once per batch.

    on_tokens: optional callback receiving every TokenSet (e.g. to collect VLAD training tokens).
    """
    out: dict[str, list[np.ndarray]] = {name: [] for name in aggregators}
    batches = load_batches(paths, size, batch_size)
    total = (len(paths) + batch_size - 1) // batch_size
    with torch.inference_mode():
        for images in tqdm(batches, total=total, desc=desc, unit="batch", leave=False):
            tokens: TokenSet = encode_tokens(model, images)
            if on_tokens is not None:
                on_tokens(tokens)
            for name, agg in aggregators.items():
                out[name].append(agg(tokens).float().cpu().numpy())
    return {name: np.concatenate(parts) for name, parts in out.items()}
