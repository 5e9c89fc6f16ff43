"""Images -> descriptors for several aggregators in one backbone pass."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from ..models import preprocess
from .retrieval import IndexError_
from .tokens import TokenSet, encode_tokens

if TYPE_CHECKING:
    from .index import IndexSettings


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


from ..models.precision import DTYPES, PRECISIONS, WEIGHT_DTYPES, weight_dtype  # noqa: F401  (re-exported)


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


def read_images(root: Path, paths: Sequence[str], size: int, strict: bool = False):
    """(tensors of the readable images, their paths, {path: error} for the others)."""
    from ..models import preprocess

    tensors, ok, failed = [], [], {}
    for rel in paths:
        try:
            tensors.append(preprocess(root / rel, size=size))  # pagtm.models.images' rule
            ok.append(rel)
        except Exception as exc:  # PIL raises OSError, SyntaxError, ValueError, DecompressionBombError...
            if strict:
                said = str(exc) if str(root / rel) in str(exc) else f"cannot read image {root / rel}: {exc}"
                raise IndexError_(f"{said} (without --strict it is listed in the index's report and skipped)") from exc
            failed[rel] = f"{type(exc).__name__}: {exc}"
    return tensors, ok, failed


class Encoder:
    """Images -> descriptors with fixed settings: one model (patched as the settings say, along
    the ``kernels`` request: :func:`pagtm.kernels.resolve`) and one aggregator. The unit of work
    of both engines."""

    def __init__(self, settings: IndexSettings, weights: str | None = None, threads: int | None = None,
                 kernels: str | dict | None = None):
        import torch

        from .. import merging, models
        from . import aggregators as aggs

        if threads:
            torch.set_num_threads(threads)
        self.settings = settings
        self.model = models.load(settings.model_name, weights)
        if settings.method != "none" and settings.r > 0:
            from ..kernels import build

            build.ops_or_none()  # an index is a batch job: built (or found) first, every image along one path
            merging.apply(self.model, settings.method, settings.r, kernels=kernels, **settings.options)
        if settings.aggregator in aggs.NEEDS_VOCABULARY:
            raise IndexError_(f"--agg {settings.aggregator} needs a vocabulary fitted on the database, which pagtm "
                              "index does not build yet; use cls, mean or gem")
        self.aggregator = aggs.build(settings.aggregator, settings.size_weighted, weights=weights)
        self.autocast = DTYPES[settings.dtype]

    def warm_up(self, batch: int | Sequence[int] = 1, runs: int = 2) -> dict[tuple[int, int], list[float]]:
        """Run the whole encoding (backbone, merging, aggregator) ``runs`` times on blank images of
        the settings' size at each ``batch`` before the first real query, so that the first frame
        does not pay the one-time cost of every new token count (:func:`pagtm.warm_up`).
        Returns {(size, batch): [seconds of each run]}: the first is the cold cost."""
        from ..models.warmup import warm_up

        def forward(images):
            return self.aggregator(encode_batch(self.model, images, self.autocast))

        return warm_up(self.model, self.settings.image_size, batch, runs=runs, forward=forward)

    def __call__(self, root: Path, paths: Sequence[str], strict: bool = False):
        """(L2-normalised descriptors [n, D], paths of those n, {path: error})."""
        import torch

        from .encode import encode_batch
        from .retrieval import l2_normalize

        tensors, ok, failed = read_images(root, paths, self.settings.image_size, strict)
        out = []
        b = self.settings.batch_size
        with torch.inference_mode():
            for i in range(0, len(tensors), b):
                tokens = encode_batch(self.model, torch.stack(tensors[i : i + b]), self.autocast)
                out.append(self.aggregator(tokens).float().numpy())
        desc = l2_normalize(np.concatenate(out)) if out else np.zeros((0, 0), np.float32)
        return desc, ok, failed
