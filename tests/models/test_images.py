"""Every image mode becomes the 8-bit RGB its pixels mean; unusable files are named."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from pagtm.models import preprocess
from pagtm.models.images import ImageError, check_images, open_rgb, to_rgb

RAMP = np.tile(np.arange(0, 256, 4, dtype=np.uint8), (64, 1))  # 64 x 64 horizontal ramp, 0..252


def _rgb(img) -> np.ndarray:
    return np.asarray(to_rgb(img), dtype=np.int16)


def test_16_bit_png_is_scaled_not_clipped(tmp_path):
    path = tmp_path / "depth16.png"
    Image.fromarray(RAMP.astype(np.uint16) * 257).save(path)
    with Image.open(path) as raw:
        assert raw.mode.startswith("I;16")
        clipped = np.asarray(raw.convert("RGB"))
    assert (clipped == 255).mean() > 0.9  # what a plain convert("RGB") makes of it
    got = np.asarray(open_rgb(path), dtype=np.int16)
    assert np.abs(got - RAMP[..., None]).max() == 0
    assert (got == 255).mean() == 0


@pytest.mark.parametrize("mode", ["L", "1", "CMYK", "YCbCr", "P"])
def test_modes_without_alpha_keep_their_colours(mode):
    rgb = Image.fromarray(np.stack([RAMP, RAMP[::-1], np.full_like(RAMP, 90)], -1), "RGB")
    src = rgb.convert("L") if mode in ("L", "1") else rgb
    img = src.convert(mode) if mode != "P" else rgb.quantize(256)
    want = np.asarray(img.convert("RGB"), dtype=np.int16)
    assert to_rgb(img).mode == "RGB" and np.array_equal(_rgb(img), want)


def test_alpha_is_composited_onto_the_imagenet_mean():
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., 0] = 255  # red everywhere, hidden where transparent
    rgba[:2, :, 3] = 255  # top half opaque
    out = _rgb(Image.fromarray(rgba, "RGBA"))
    assert (out[:2] == [255, 0, 0]).all()
    assert (out[2:] == [124, 116, 104]).all()  # transparent: the mean colour, 0 after normalisation
    x = preprocess(Image.fromarray(rgba, "RGBA"), size=14)
    assert x[:, -1, :].abs().max() < 0.01  # the bottom row, transparent, is ~0 after normalisation


def test_palette_transparency_and_la():
    p = Image.new("P", (4, 4), 0)
    p.putpalette([255, 0, 0, 0, 255, 0] + [0] * 762)
    p.info["transparency"] = 0
    assert (_rgb(p) == [124, 116, 104]).all()
    la = Image.fromarray(np.stack([np.full((4, 4), 200, np.uint8), np.full((4, 4), 255, np.uint8)], -1), "LA")
    assert (_rgb(la) == 200).all()


@pytest.mark.parametrize("values, want", [
    (RAMP.astype(np.int32), RAMP),  # 8-bit content in a 32-bit image
    (RAMP.astype(np.int32) * 257, RAMP),  # 16-bit content
    (RAMP.astype(np.float32) / 255, RAMP),  # float 0-1
])
def test_32_bit_and_float_images(values, want):
    got = _rgb(Image.fromarray(values))
    assert np.abs(got[..., 0] - want).max() <= 1


def test_out_of_range_float_image_is_refused():
    with pytest.raises(ImageError, match="outside 0-255 and 0-65535"):
        to_rgb(Image.fromarray(np.full((4, 4), -3.0, np.float32)))


def test_oversized_image_is_refused_before_decoding(tmp_path):
    path = tmp_path / "big.png"
    Image.new("L", (40, 30)).save(path)
    with pytest.raises(ImageError, match=f"image {path} is 40x30 .* above the limit"):
        open_rgb(path, max_pixels=1000)
    assert open_rgb(path).size == (40, 30)


def test_decompression_bomb_is_named(tmp_path):
    """A PNG whose header claims 20000 x 20000 pixels: refused from the header, never decoded."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    path = tmp_path / "bomb.png"
    header = struct.pack(">IIBBBBB", 20000, 20000, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 100))
                     + chunk(b"IEND", b""))
    with pytest.raises(ImageError, match=f"image {path} is above the limit of 89 M pixels, a decompression bomb"):
        open_rgb(path)


def test_truncated_and_missing_files_are_listed_together(tmp_path):
    good, cut, text = tmp_path / "good.jpg", tmp_path / "cut.jpg", tmp_path / "notes.jpg"
    Image.fromarray(np.stack([RAMP] * 3, -1)).save(good, quality=95)
    cut.write_bytes(good.read_bytes()[:300])
    text.write_text("not an image")
    with pytest.raises(ImageError) as err:
        check_images([good, cut, text, tmp_path / "gone.jpg"], "query")
    msg = str(err.value)
    assert msg.startswith("3 of 4 query images cannot be used")
    assert str(cut) in msg and str(text) in msg and f"image {tmp_path / 'gone.jpg'} does not exist" in msg
    assert str(good) not in msg
    check_images([good])  # passes
