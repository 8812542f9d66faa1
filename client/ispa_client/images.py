"""Turning user images into ``ispa.pose.v1.Image`` messages.

An image argument may be

* a path (``str`` or ``os.PathLike``) to a JPEG, PNG or WebP file: its bytes
  are sent as they are, undecoded;
* ``bytes``: an encoded JPEG, PNG or WebP file, sent as it is;
* a ``numpy.ndarray`` of shape (h, w, 3) and dtype uint8 (RGB, row-major):
  sent as a ``RawImage`` without re-encoding;
* a ``PIL.Image.Image``: converted to RGB and sent as a ``RawImage``.

The server decodes encoded images without applying EXIF orientation, so boxes
refer to the pixels as stored in the file.
"""

from __future__ import annotations

import io
import os
from typing import TYPE_CHECKING, Union

import numpy as np

from ispa.pose.v1 import pose_pb2
from ispa_client.errors import InvalidArgument

if TYPE_CHECKING:
    from PIL import Image as PILImage

ImageLike = Union[str, "os.PathLike[str]", bytes, np.ndarray, "PILImage.Image"]
"""Anything :func:`to_proto_image` accepts."""


def to_proto_image(image: ImageLike) -> pose_pb2.Image:
    """Build the wire message for one image.

    Parameters
    ----------
    image : path, encoded bytes, (h, w, 3) uint8 array, or PIL image

    Raises
    ------
    InvalidArgument
        For arrays of the wrong shape or dtype and for unsupported types.
    OSError
        When a path cannot be read.
    """
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        if not data:
            raise InvalidArgument("image bytes are empty")
        return pose_pb2.Image(encoded=data)
    if isinstance(image, (str, os.PathLike)):
        with open(image, "rb") as f:
            return to_proto_image(f.read())
    if isinstance(image, np.ndarray):
        return _raw(image)
    if _is_pil_image(image):
        return _raw(np.asarray(image.convert("RGB")))
    raise InvalidArgument(
        f"unsupported image type {type(image).__name__}: "
        "expected a path, encoded bytes, an (h, w, 3) uint8 array or a PIL image"
    )


def load_rgb(image: ImageLike) -> np.ndarray:
    """Decode any accepted image to pixels (for overlays and size checks).

    Returns
    -------
    rgb : (h, w, 3) uint8
    """
    from PIL import Image as PILImage

    if isinstance(image, np.ndarray):
        _check_array(image)
        return image
    if isinstance(image, (bytes, bytearray, memoryview)):
        with PILImage.open(io.BytesIO(bytes(image))) as im:
            return np.asarray(im.convert("RGB"))
    if isinstance(image, (str, os.PathLike)):
        with PILImage.open(image) as im:
            return np.asarray(im.convert("RGB"))
    if _is_pil_image(image):
        return np.asarray(image.convert("RGB"))
    raise InvalidArgument(f"unsupported image type {type(image).__name__}")


def _raw(array: np.ndarray) -> pose_pb2.Image:
    _check_array(array)
    h, w, _ = array.shape
    rgb = np.ascontiguousarray(array).tobytes()
    return pose_pb2.Image(raw=pose_pb2.RawImage(rgb=rgb, width=w, height=h))


def _check_array(array: np.ndarray) -> None:
    if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
        raise InvalidArgument(
            f"image array must be (h, w, 3) uint8 RGB, got {array.shape} {array.dtype}"
        )
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise InvalidArgument("image array is empty")


def _is_pil_image(obj: object) -> bool:
    # Checked by duck type so that pillow is only imported when it is used.
    return hasattr(obj, "convert") and hasattr(obj, "size") and hasattr(obj, "mode")
