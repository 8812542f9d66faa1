"""Decoding and validating input photos (no grpc).

Encoded JPEG, PNG and WebP files are decoded to 8-bit RGB: greyscale, palette, 16-bit
and alpha images are all converted (alpha is dropped, not composited; EXIF orientation
is not applied, so boxes refer to the pixels as stored).  The pixel limit is checked on
the header, which :func:`PIL.Image.open` reads without decoding the pixels, so an
oversized image is rejected before any large allocation; Pillow's own decompression-bomb
guard (:data:`PIL.Image.MAX_IMAGE_PIXELS`) is a second line behind it.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
from PIL import Image, UnidentifiedImageError

from ispa_server.errors import ImageTooLarge, InvalidImage

FORMATS = ("JPEG", "PNG", "WEBP")
"""Encoded formats accepted (Pillow format names)."""


_PILLOW_LIMIT = 0


def configure_pillow(max_pixels: int) -> None:
    """Set Pillow's process-wide decompression-bomb limit to ``max_pixels``.

    Called once by the server at start-up (never at import). Pillow raises above twice
    the limit while reading the header, which :func:`decode_encoded` maps to
    :class:`ImageTooLarge`; between one and two times the limit it only warns, and our own
    header check rejects those images, so the warning is silenced (it would only repeat
    the rejection on stderr).
    """
    # Process-wide: with several servers in one process (tests) keep the largest limit,
    # so one server's small limit never rejects another's images; each server's own
    # limit is enforced by check_pixels on the header.
    global _PILLOW_LIMIT
    _PILLOW_LIMIT = max(_PILLOW_LIMIT, int(max_pixels))
    Image.MAX_IMAGE_PIXELS = _PILLOW_LIMIT
    warnings.filterwarnings("ignore", category=Image.DecompressionBombWarning)


def check_pixels(width: int, height: int, max_pixels: int) -> None:
    """Raise :class:`InvalidImage` for an empty size, :class:`ImageTooLarge` past the limit."""
    if width < 1 or height < 1:
        raise InvalidImage(f"image is empty ({width}×{height} pixels)")
    if width * height > max_pixels:
        raise ImageTooLarge(
            f"image has {width}×{height} = {width * height} pixels, more than the "
            f"server's limit of {max_pixels}"
        )


def decode_encoded(data: bytes, max_pixels: int) -> np.ndarray:
    """Decode a JPEG, PNG or WebP file to RGB.

    Parameters
    ----------
    data : bytes
        The complete file.
    max_pixels : int
        Largest width·height accepted.

    Returns
    -------
    rgb : (H, W, 3) uint8

    Raises
    ------
    InvalidImage
        Empty, undecodable, truncated, or of another format.
    ImageTooLarge
        More than ``max_pixels`` pixels (checked on the header, before decoding).
    """
    if not data:
        raise InvalidImage("image is empty (0 bytes)")
    try:
        # Only the header is read here; the pixels are decoded by load() after the check.
        with Image.open(io.BytesIO(data), formats=FORMATS) as im:
            width, height = im.size
            check_pixels(width, height, max_pixels)
            im.load()
            return to_rgb8(im)
    except (InvalidImage, ImageTooLarge):
        raise
    except Image.DecompressionBombError as exc:
        raise ImageTooLarge(f"image has too many pixels for this server: {exc}") from exc
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, EOFError) as exc:
        # Pillow reports corrupt and truncated files through all of these.
        raise InvalidImage(f"image cannot be decoded as JPEG, PNG or WebP: {exc}") from exc


def to_rgb8(im: Image.Image) -> np.ndarray:
    """Any Pillow image mode → (H, W, 3) uint8 RGB.

    16-bit and 32-bit integer greyscale ("I;16*", "I") are scaled from their 16-bit range
    rather than clipped; float greyscale ("F") is taken as 0..255; alpha is dropped.
    """
    mode = im.mode
    if mode == "RGB":
        return np.asarray(im, dtype=np.uint8).copy()
    if mode.startswith("I;16") or mode == "I":
        grey = np.asarray(im).astype(np.float64)
        grey8 = np.clip(np.round(grey / 257.0), 0, 255).astype(np.uint8)
        return np.repeat(grey8[..., None], 3, axis=2)
    if mode == "F":
        grey8 = np.clip(np.round(np.asarray(im, dtype=np.float64)), 0, 255).astype(np.uint8)
        return np.repeat(grey8[..., None], 3, axis=2)
    if mode == "P" or mode == "PA":
        # A palette may carry transparency; go through RGBA so it is dropped cleanly.
        im = im.convert("RGBA")
    return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()


def from_raw(rgb: bytes, width: int, height: int, max_pixels: int) -> np.ndarray:
    """Wrap already-decoded RGB bytes as an image, checking the size and byte count.

    Parameters
    ----------
    rgb : bytes
        ``width·height·3`` bytes, row-major, R, G, B per pixel.
    width, height : int
        Pixels.
    max_pixels : int
        Largest width·height accepted.

    Returns
    -------
    rgb : (height, width, 3) uint8, read-only view of ``rgb``
    """
    check_pixels(width, height, max_pixels)
    expected = width * height * 3
    if len(rgb) != expected:
        raise InvalidImage(
            f"raw image of {width}×{height} pixels needs {expected} bytes (RGB), got {len(rgb)}"
        )
    return np.frombuffer(rgb, dtype=np.uint8).reshape(height, width, 3)


def encode_png_u8(mask: np.ndarray) -> bytes:
    """Encode an (H, W) uint8 image as an 8-bit greyscale PNG."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(mask, dtype=np.uint8), "L").save(buf, format="PNG")
    return buf.getvalue()
