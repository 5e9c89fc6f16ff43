"""Image files -> 8-bit RGB, the same rule everywhere pagtm reads an image (eval, table, index, show).

- 16-bit grayscale (``I;16``) is scaled to 8 bits (v / 257), not clipped at 255;
- 32-bit integer (``I``) and float (``F``) images are taken as 8-bit when their values lie in
  0-255, 16-bit when in 0-65535 (integers), 0-1 when float; other ranges are refused;
- palette images with transparency, and every mode with alpha, are composited onto the ImageNet
  mean colour, so transparent pixels become zeros after normalisation (no signal);
- CMYK, YCbCr, bilevel and grayscale go through Pillow's own conversion;
- an image above :data:`MAX_PIXELS` pixels (Pillow's decompression-bomb limit) is refused with
  its file named, before it is decoded.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

MAX_PIXELS = 89_478_485  # Pillow's Image.MAX_IMAGE_PIXELS: a 8.9k x 10k photo; decompression bombs are far above
_BACKGROUND = (124, 116, 104)  # round(255 * ImageNet mean): 0 after normalisation
_ALPHA_MODES = {"RGBA", "RGBa", "LA", "La", "PA"}


_CHECKED: set[tuple] = set()  # (path, size, mtime, limit) of files that passed check_images in this process


class ImageError(ValueError):
    """An image file that cannot be used, named with the reason and the fix."""


def _scale(arr: np.ndarray, path: str) -> np.ndarray:
    """Values of a 16/32-bit or float image -> uint8 by the range rule of the module docstring."""
    lo, hi = (float(arr.min()), float(arr.max())) if arr.size else (0.0, 0.0)
    if arr.dtype.kind == "f":
        if not np.isfinite(arr).all():
            raise ImageError(f"image {path}: float pixels include NaN or infinity; save it as an 8-bit image")
        if lo >= 0 and hi <= 1:
            return np.round(arr * 255).astype(np.uint8)
    if lo >= 0 and hi <= 255:
        return np.round(arr).astype(np.uint8)
    if arr.dtype.kind in "iu" and lo >= 0 and hi <= 65535:
        return np.round(arr.astype(np.float64) / 257).astype(np.uint8)
    raise ImageError(f"image {path}: {arr.dtype} pixel values span {lo:g}..{hi:g}, outside 0-255 and 0-65535; "
                     "save it as an 8- or 16-bit image")


def to_rgb(image: Image.Image, path: str | Path = "<image>") -> Image.Image:
    """Any Pillow mode -> 8-bit RGB (module docstring)."""
    mode = image.mode
    if mode == "RGB":
        return image
    if mode.startswith("I;16") or mode in ("I", "F"):
        arr = np.asarray(image)
        if arr.ndim != 2:
            raise ImageError(f"image {path}: mode {mode} with shape {arr.shape} is not a grayscale image")
        return Image.fromarray(_scale(arr, str(path)), "L").convert("RGB")
    if mode == "P" and "transparency" in image.info:
        image, mode = image.convert("RGBA"), "RGBA"
    if mode in _ALPHA_MODES:
        rgba = image.convert("RGBA")
        background = Image.new("RGBA", rgba.size, _BACKGROUND + (255,))
        return Image.alpha_composite(background, rgba).convert("RGB")
    try:
        return image.convert("RGB")
    except (ValueError, OSError) as exc:
        raise ImageError(f"image {path}: cannot convert mode {mode} to RGB ({exc}); save it as RGB") from None


def open_rgb(path: str | Path, max_pixels: int = MAX_PIXELS) -> Image.Image:
    """Open, check the size, decode fully and convert one file to 8-bit RGB; any failure is an
    :class:`ImageError` naming the file."""
    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as img:
                w, h = img.size
                if w * h > max_pixels:
                    raise ImageError(f"image {path} is {w}x{h} = {w * h / 1e6:.0f} M pixels, above the limit of "
                                     f"{max_pixels / 1e6:.0f} M (a decompression bomb, or far larger than the model "
                                     "input); downscale it")
                img.load()
                return to_rgb(img, path)
    except ImageError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise ImageError(f"image {path} is above the limit of {max_pixels / 1e6:.0f} M pixels, a decompression bomb "
                         f"or far larger than the model input ({exc}); downscale it") from None
    except FileNotFoundError:
        raise ImageError(f"image {path} does not exist") from None
    except Exception as exc:  # PIL: UnidentifiedImageError, OSError (truncated), SyntaxError, ValueError...
        raise ImageError(f"cannot read image {path}: {exc}; replace or remove the file") from None


def check_images(paths: Sequence[str | Path], role: str = "image", max_pixels: int = MAX_PIXELS,
                 shown: int = 5) -> None:
    """Open and decode every image before any model runs; one error lists every bad file (the
    first ``shown`` with their reasons)."""
    bad = []
    for p in paths:
        try:
            st = Path(p).stat()
            stamp = (str(Path(p).resolve()), st.st_size, st.st_mtime_ns, max_pixels)
        except OSError:
            stamp = None
        if stamp is not None and stamp in _CHECKED:
            continue
        try:
            open_rgb(p, max_pixels).close()
        except ImageError as exc:
            bad.append(str(exc))
        else:
            if stamp is not None:
                _CHECKED.add(stamp)
    if bad:
        more = f"; and {len(bad) - shown} more" if len(bad) > shown else ""
        raise ImageError(f"{len(bad)} of {len(paths)} {role} images cannot be used: " + "; ".join(bad[:shown]) + more)
