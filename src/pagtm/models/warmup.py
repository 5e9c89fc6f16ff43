"""Warming a model up ahead of its first real input, so the first frame is not the slowest.

The first forward at a new input size pays once for what later ones reuse: oneDNN builds a
kernel for every matmul shape (a merging model meets a different token count in every block),
the position embedding is resized to the grid, the merge schedule is planned, pagtm's C++
kernels are loaded, and the allocator grows its pools. The schedule fixes every token count of
an input size, so one forward per (size, batch) covers every shape that input will meet.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import torch
from torch import nn


def warm_up(model: nn.Module, size: int | Iterable[int] = 322, batch: int | Iterable[int] = 1,
            dtype: torch.dtype | None = None, runs: int = 2,
            forward: Callable[[torch.Tensor], object] | None = None) -> dict[tuple[int, int], list[float]]:
    """Run ``runs`` forwards on a blank image batch of every (size, batch) before real use.

    model: a DINOv2 ViT, patched or not (its device is used); size / batch: one value or several;
    dtype: the autocast dtype the model will run in (None: none); forward: what the application
    calls (e.g. a ``torch.compile``'d ``model.forward_features``), default ``model.forward_features``.
    Returns {(size, batch): [seconds of each run]}: the first is the cold cost, the last what a
    warm frame costs.
    """
    sizes = [size] if isinstance(size, int) else list(size)
    batches = [batch] if isinstance(batch, int) else list(batch)
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    param = next(model.parameters())
    call = forward or model.forward_features
    device = param.device
    times: dict[tuple[int, int], list[float]] = {}
    with torch.inference_mode():
        for s in sizes:
            for b in batches:
                images = torch.zeros(b, 3, s, s, device=device, dtype=param.dtype)
                seconds = []
                for _ in range(runs):
                    start = time.perf_counter()
                    with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
                        call(images)
                    if device.type == "cuda":
                        torch.cuda.synchronize(device)
                    seconds.append(time.perf_counter() - start)
                times[(s, b)] = seconds
    return times
