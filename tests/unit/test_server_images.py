"""Decoding and validating input photos."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image, ImageFile

from ispa_server.errors import ImageTooLarge, InvalidImage
from ispa_server.images import decode_encoded, encode_png_u8, from_raw

LIMIT = 10_000_000


def encode(im: Image.Image, fmt: str, **kw: object) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format=fmt, **kw)
    return buf.getvalue()


def rgb_array(h: int = 12, w: int = 16) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("fmt", ["PNG", "WEBP"])
def test_lossless_rgb_round_trip(fmt: str) -> None:
    a = rgb_array()
    kw = {"lossless": True} if fmt == "WEBP" else {}
    out = decode_encoded(encode(Image.fromarray(a), fmt, **kw), LIMIT)
    assert out.dtype == np.uint8 and out.shape == (12, 16, 3)
    np.testing.assert_array_equal(out, a)


def test_jpeg_decodes_to_rgb() -> None:
    out = decode_encoded(encode(Image.fromarray(rgb_array()), "JPEG"), LIMIT)
    assert out.shape == (12, 16, 3) and out.dtype == np.uint8


def test_greyscale_becomes_three_equal_channels() -> None:
    grey = np.arange(12 * 16, dtype=np.uint8).reshape(12, 16)
    out = decode_encoded(encode(Image.fromarray(grey, "L"), "PNG"), LIMIT)
    assert out.shape == (12, 16, 3)
    np.testing.assert_array_equal(out[..., 0], grey)
    np.testing.assert_array_equal(out[..., 2], grey)


def test_16_bit_greyscale_is_scaled_not_clipped() -> None:
    grey16 = np.array([[0, 257 * 100, 65535]], dtype=np.uint16)
    im = Image.fromarray(grey16)
    assert im.mode.startswith("I")
    out = decode_encoded(encode(im, "PNG"), LIMIT)
    np.testing.assert_array_equal(out[0, :, 0], [0, 100, 255])


def test_alpha_is_dropped() -> None:
    rgba = np.zeros((4, 4, 4), dtype=np.uint8)
    rgba[..., 0] = 200
    rgba[..., 3] = 0  # fully transparent: the colour stays, not composited
    out = decode_encoded(encode(Image.fromarray(rgba, "RGBA"), "PNG"), LIMIT)
    assert out.shape == (4, 4, 3) and (out[..., 0] == 200).all()


def test_palette_with_transparency() -> None:
    im = Image.fromarray(rgb_array()).convert("P", palette=Image.Palette.ADAPTIVE, colors=8)
    im.info["transparency"] = 0
    out = decode_encoded(encode(im, "PNG", transparency=0), LIMIT)
    assert out.shape == (12, 16, 3) and out.dtype == np.uint8


def test_la_and_one_bit_modes() -> None:
    la = Image.fromarray(np.full((3, 3, 2), 128, dtype=np.uint8), "LA")
    assert decode_encoded(encode(la, "PNG"), LIMIT).shape == (3, 3, 3)
    one = Image.fromarray(np.eye(5, dtype=bool))
    out = decode_encoded(encode(one, "PNG"), LIMIT)
    assert out.shape == (5, 5, 3) and out.max() == 255


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"not an image at all",
        b"\x89PNG\r\n\x1a\n" + b"\x00" * 20,  # PNG signature, garbage after it
    ],
)
def test_undecodable_is_invalid_image(data: bytes) -> None:
    with pytest.raises(InvalidImage):
        decode_encoded(data, LIMIT)


def test_truncated_file_is_invalid_image() -> None:
    data = encode(Image.fromarray(rgb_array(64, 64)), "PNG")
    with pytest.raises(InvalidImage):
        decode_encoded(data[: len(data) // 2], LIMIT)


def test_other_formats_are_refused() -> None:
    data = encode(Image.fromarray(rgb_array()), "BMP")
    with pytest.raises(InvalidImage, match="JPEG, PNG or WebP"):
        decode_encoded(data, LIMIT)


def test_pixel_limit_is_checked_on_the_header_before_decoding(monkeypatch) -> None:
    data = encode(Image.fromarray(rgb_array(100, 100)), "PNG")

    def no_load(self: Image.Image) -> None:
        raise AssertionError("pixels were decoded before the size check")

    monkeypatch.setattr(ImageFile.ImageFile, "load", no_load)
    with pytest.raises(ImageTooLarge):
        decode_encoded(data, max_pixels=100 * 100 - 1)


def test_huge_header_is_rejected_cheaply() -> None:
    # A valid PNG header claiming 100000 x 100000 pixels with no pixel data behind it.
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 8, 2, 0, 0, 0)
    data = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")
    with pytest.raises(ImageTooLarge):
        decode_encoded(data, LIMIT)


def test_raw_rgb() -> None:
    a = rgb_array(3, 5)
    out = from_raw(a.tobytes(), 5, 3, LIMIT)
    np.testing.assert_array_equal(out, a)


@pytest.mark.parametrize(
    ("nbytes", "w", "h", "error"),
    [
        (5 * 3 * 3 - 1, 5, 3, InvalidImage),
        (5 * 3 * 3 + 3, 5, 3, InvalidImage),
        (0, 0, 3, InvalidImage),
        (0, 5, 0, InvalidImage),
        (0, 0, 0, InvalidImage),
        (3 * 4000 * 4000, 4000, 4000, ImageTooLarge),
    ],
)
def test_raw_rejects_bad_sizes(nbytes: int, w: int, h: int, error: type) -> None:
    with pytest.raises(error):
        from_raw(b"\x00" * nbytes, w, h, LIMIT)


def test_png_mask_encoding() -> None:
    mask = np.zeros((7, 9), dtype=np.uint8)
    mask[2:5, 3:6] = 255
    with Image.open(io.BytesIO(encode_png_u8(mask))) as im:
        assert im.mode == "L" and im.size == (9, 7)
        np.testing.assert_array_equal(np.asarray(im), mask)
