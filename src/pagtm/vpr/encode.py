"""Images -> descriptors for several aggregators in one backbone pass, with a disk cache."""

from __future__ import annotations

import hashlib
import json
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


def files_fingerprint(paths: Sequence[Path]) -> str:
    """Hash of the file names, sizes and modification times (changes when the images do)."""
    h = hashlib.sha1()
    for p in paths:
        st = Path(p).stat()
        h.update(f"{Path(p).resolve()}|{st.st_size}|{int(st.st_mtime)}\n".encode())
    return h.hexdigest()[:16]


class DescriptorCache:
    """npz files under ``root`` keyed by a hash of everything that changes the descriptors."""

    def __init__(self, root: Path | None):
        self.root = Path(root) if root else None

    @staticmethod
    def key(**parts) -> str:
        return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:20]

    def get(self, key: str) -> np.ndarray | None:
        if self.root is None:
            return None
        path = self.root / f"{key}.npy"
        return np.load(path) if path.is_file() else None

    def put(self, key: str, value: np.ndarray) -> None:
        if self.root is None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f"{key}.tmp.npy"
        np.save(tmp, value)
        tmp.replace(self.root / f"{key}.npy")
