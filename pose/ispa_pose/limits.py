"""The ranges a session's and a request's options must lie in: one home for the settings,
the session store, the converters and the aligner (and ``docs/server.md``)."""

from __future__ import annotations

from ispa_pose.geometry import COARSE_BINS

DEFAULT_IMAGE_SIZE = 192
"""Template render size of sessions that choose none (``ISPA_DEFAULT_IMAGE_SIZE`` unset),
pixels, for the shipped 160² networks; also the size the lab measures at."""
DEFAULT_INFERENCE_THREADS = 1
"""onnxruntime intra-op threads per network by default (``ISPA_INFERENCE_THREADS``); the
lab's in-process loops run alike."""
DEFAULT_MAX_IMAGE_PIXELS = 4096 * 4096
"""Largest photo a server accepts by default (``ISPA_MAX_IMAGE_PIXELS``), pixels."""
IMAGE_SIZE_RANGE = (96, 384)
"""Template render sizes (the ``image_size`` session option) the server accepts, pixels."""
MAX_ITERATIONS_RANGE = (1, 50)
"""Allowed refinement iteration counts per request."""
MAX_HYPOTHESES = COARSE_BINS.azimuth_bins
"""Most coarse hypotheses per alignment: one per coarse azimuth class (16)."""
MAX_TAU_DEG = 180.0
"""Largest stop tolerance per axis, degrees."""
