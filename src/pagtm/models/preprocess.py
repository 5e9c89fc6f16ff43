"""Image pre-processing for DINOv2: RGB, resize, ImageNet mean/std."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def nearest_multiple(size: int, patch_size: int = 14) -> int:
    """The multiple of the patch size closest to ``size`` (at least one patch)."""
    return max(patch_size, round(size / patch_size) * patch_size)


def fit_to_patch(size: tuple[int, int], patch_size: int = 14, on_mismatch: str = "resize") -> tuple[int, int]:
    """Check (H, W) against the patch size.

    on_mismatch="resize" rounds each side to the nearest multiple of the patch size;
    "error" refuses sizes that are not multiples.
    """
    h, w = size
    if h % patch_size == 0 and w % patch_size == 0:
        return h, w
    near = (nearest_multiple(h, patch_size), nearest_multiple(w, patch_size))
    if on_mismatch == "error":
        raise ValueError(
            f"image size {h}x{w} is not a multiple of the patch size {patch_size}; use "
            f"{near[0]}x{near[1]} or pass on_mismatch='resize'"
        )
    if on_mismatch != "resize":
        raise ValueError(f"on_mismatch must be 'resize' or 'error', got {on_mismatch!r}")
    return near  # type: ignore[return-value]


def preprocess(
    image: Image.Image | str | Path,
    size: int | tuple[int, int] = 322,
    patch_size: int = 14,
    on_mismatch: str = "resize",
) -> torch.Tensor:
    """One image (a path or a Pillow image of any mode, converted by :mod:`pagtm.models.images`)
    -> normalised tensor [3, H, W] with H, W multiples of the patch size."""
    from .images import open_rgb, to_rgb

    image = to_rgb(image) if isinstance(image, Image.Image) else open_rgb(image)
    hw = (size, size) if isinstance(size, int) else tuple(size)
    h, w = fit_to_patch(hw, patch_size, on_mismatch)
    image = image.resize((w, h), Image.BICUBIC)
    arr = np.asarray(image, dtype=np.float32) / 255.0
    arr = (arr - IMAGENET_MEAN) / IMAGENET_STD
    return torch.from_numpy(arr.astype(np.float32)).permute(2, 0, 1).contiguous()
