"""Active viewpoint localization, simulated: the camera and an in-process localizer.

The episode loop, the controllers and :class:`~ispa_client.localization.ServiceLocalizer`
are the camera's side and live in the client SDK (:mod:`ispa_client.localization`).
This module simulates what a real camera and a real server would do:

* :class:`CameraSimulator` plays the camera: it renders a mesh from the camera's current
  viewpoint as a synthetic photo (:func:`~ispa_train.synthesis.synthesize`, with one
  seed per episode, so the light, colours and background stay put while the camera
  moves, as they would in a room);
* :class:`CoreLocalizer` answers with the server's aligner in-process (what the
  measurement in :mod:`ispa_lab.applications_eval` uses: no transport, same numbers);
* :func:`simulate_with_service` plays the camera around a mesh against a running server
  (``ispa localize --simulate``, found through the ``ispa.simulators`` entry point so
  that the client never imports this package).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ispa_client import Viewpoint as ClientViewpoint
from ispa_client.angles import Move
from ispa_client.localization import (
    DEFAULT_STEPS,
    DEFAULT_SURVEY,
    DEFAULT_TAU,
    Answer,
    BoxTuple,
    Episode,
    ServiceLocalizer,
    run_episode,
)
from ispa_lab.evaluate import PHOTO_DISTANCE, PHOTO_SIZE
from ispa_pose.aligner import Aligner, AlignOptions
from ispa_pose.geometry import Viewpoint, relative_delta
from ispa_pose.preprocess import Box
from ispa_pose.rendering import TemplateRenderer
from ispa_train.synthesis import synthesize

if TYPE_CHECKING:
    from ispa_client import Session as ClientSession

CAMERA_DISTANCE = PHOTO_DISTANCE
"""Camera distance of the simulated frames, template diagonals (as ``ispa-eval``'s photos)."""
FRAME_SIZE = PHOTO_SIZE
"""Side of the simulated frames, pixels (as ``ispa-eval``'s photos)."""


def to_client(v: Viewpoint) -> ClientViewpoint:
    """A server viewpoint as the client's (what the episode loop records)."""
    return ClientViewpoint(v.azimuth, v.elevation, v.tilt, v.distance)


def to_server(v: ClientViewpoint, distance: float = CAMERA_DISTANCE) -> Viewpoint:
    """A viewpoint of an episode as the server's (``distance`` when it has none)."""
    return Viewpoint(v.azimuth, v.elevation, v.tilt, v.distance or distance)


class CoreLocalizer:
    """The server's aligner, in-process, against one template renderer.

    Parameters
    ----------
    aligner : Aligner
    renderer : TemplateRenderer
        The category template's renderer (used by this thread only).
    reference : (H, W, 3) uint8
        The reference image.
    reference_box : (x0, y0, x1, y1) or None
        Object box in ``reference``; None = the whole image.
    options : AlignOptions
        Alignment options of every image (the server's session defaults).
    symmetry : int
        The template's symmetry order (see :func:`relative_delta`).
    warm_start : bool
        Start the frame's alignment from the predicted viewpoint after the first move.
    reference_options : AlignOptions, optional
        Options of the reference's (single) alignment; ``options`` when None.
    """

    def __init__(
        self,
        aligner: Aligner,
        renderer: TemplateRenderer,
        reference: np.ndarray,
        reference_box: BoxTuple | None,
        options: AlignOptions,
        symmetry: int,
        *,
        warm_start: bool = False,
        reference_options: AlignOptions | None = None,
    ) -> None:
        self.aligner = aligner
        self.renderer = renderer
        self.options = options
        self.symmetry = symmetry
        self.warm_start = warm_start
        ref_opts = reference_options or options
        ref_box = Box(*reference_box) if reference_box is not None else None
        self._reference = aligner.align(renderer, reference, ref_box, ref_opts).viewpoint
        self.reference = to_client(self._reference)
        self.alignments = 1

    def __call__(
        self, frame: np.ndarray, box: BoxTuple, predicted: ClientViewpoint | None
    ) -> Answer:
        """Align the frame (from ``predicted`` when warm-starting) and compare."""
        start = None
        if self.warm_start and predicted is not None:
            start = Viewpoint(predicted.azimuth, predicted.elevation, predicted.tilt)
        est = self.aligner.align(
            self.renderer, frame, Box(*box), replace(self.options, start=start)
        ).viewpoint
        self.alignments += 1
        move = relative_delta(est, self._reference, self.symmetry)
        return Answer(move, to_client(est), self.reference)


@dataclass
class CameraSimulator:
    """Renders a mesh from wherever the simulated camera is.

    Parameters
    ----------
    renderer : TemplateRenderer
        A :data:`FRAME_SIZE`² renderer showing the camera's object (``set_object``).
    backgrounds : list of (H, W, 3) uint8
        Background photos.
    seed : int
        Light, colours, background and box jitter of every frame (fixed per episode).
    """

    renderer: TemplateRenderer
    backgrounds: Sequence[np.ndarray]
    seed: int

    def frame(self, camera: ClientViewpoint | Viewpoint) -> tuple[np.ndarray, BoxTuple]:
        """The camera's frame at ``camera`` and the object's (detector-like) box in it."""
        v = Viewpoint(camera.azimuth, camera.elevation, camera.tilt, CAMERA_DISTANCE)
        photo = synthesize(
            np.random.default_rng(self.seed), self.renderer, self.backgrounds, v, occlusion=0.0
        )
        b = clip_box(photo.box, photo.full.shape)
        return photo.full, (b.x0, b.y0, b.x1, b.y1)


def clip_box(b: Box, shape: tuple[int, ...]) -> Box:
    """The box limited to the image (the server refuses boxes outside it)."""
    h, w = shape[:2]
    return Box(max(0.0, b.x0), max(0.0, b.y0), min(float(w), b.x1), min(float(h), b.y1))


def strip_image(
    reference: np.ndarray, episode: Episode, tile: int = 240, captions: bool = True
) -> np.ndarray:
    """A strip picture: the reference, then the camera's view at every step.

    Each tile has a two-line caption under it (the camera's viewpoint; the move it was
    told to make), its letters a tenth of the tile high and outlined, so that they read
    at the strip's own size.

    Returns
    -------
    (tile + caption, (1 + n)·tile, 3) uint8
    """
    from PIL import Image, ImageDraw

    from ispa_client.overlay import draw_text

    tiles = [reference] + list(episode.frames)
    labels = [("reference", "")]
    for i, s in enumerate(episode.steps):
        c, m = s.camera, s.move
        move = f"move {m[0]:+.0f} {m[1]:+.0f} {m[2]:+.0f}" if s.moved else "stop"
        labels.append((f"{i}: {c.azimuth:.0f}/{c.elevation:.0f}/{c.tilt:.0f}", move))
    if len(labels) < len(tiles):
        f = episode.final
        labels.append((f"end: {f.azimuth:.0f}/{f.elevation:.0f}/{f.tilt:.0f}", ""))
    px = max(12, tile // 10)
    pad = (2 * px + px // 2 + 4) if captions else 0
    out = np.zeros((tile + pad, tile * len(tiles), 3), np.uint8)
    for i, img in enumerate(tiles):
        h, w = img.shape[:2]
        s = tile / max(h, w)
        small = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))))
        y, x = (tile - small.shape[0]) // 2, i * tile + (tile - small.shape[1]) // 2
        out[y : y + small.shape[0], x : x + small.shape[1]] = small
    if not captions:
        return out
    canvas = Image.fromarray(out, "RGB")
    draw = ImageDraw.Draw(canvas)
    for i, (first, second) in enumerate(labels):
        draw_text(draw, (i * tile + 4, tile + 2), first, px)
        if second:
            draw_text(draw, (i * tile + 4, tile + 2 + px + px // 4), second, px)
    return np.asarray(canvas)


@dataclass
class Simulation:
    """A simulated episode against a running server (``ispa localize --simulate``).

    Attributes
    ----------
    episode : Episode
    reference : (H, W, 3) uint8
        The reference image as decoded.
    strip : (h, w, 3) uint8
        Reference, then the camera's view at every step and at the end.
    calls : int
        RPCs sent (EstimateRelativeViewpoint once, then one Align per step).
    """

    episode: Episode
    reference: np.ndarray
    strip: np.ndarray
    calls: int


def simulate_with_service(
    session: ClientSession,
    symmetry: int,
    mesh: str | Path,
    reference: bytes,
    *,
    reference_box: tuple[float, float, float, float] | None = None,
    start: ClientViewpoint | None = None,
    tau: float | Move = DEFAULT_TAU,
    max_steps: int = DEFAULT_STEPS,
    controller: str = "fused",
    survey: int = DEFAULT_SURVEY,
    backgrounds: Sequence[str | Path] = (),
    seed: int = 0,
    up: str = "z",
    front: str = "-y",
) -> Simulation:
    """Play the camera around ``mesh`` until the server says its view matches ``reference``.

    Parameters
    ----------
    session : ispa_client.Session
        Open session on the mesh's category template.
    symmetry : int
        That template's ``symmetry_order``.
    mesh : path
        The object the camera looks at (OBJ/PLY/GLB/...), ``up``/``front`` its frame.
    reference : bytes
        The reference image file (JPEG/PNG/WebP), sent as is.
    start : Viewpoint, optional
        The camera's starting viewpoint (drawn like PASCAL3D+ from ``seed`` when None).
    controller, survey
        How the camera moves (:func:`run_episode`); unlike there, a survey of
        :data:`DEFAULT_SURVEY` frames is the default here, as in the CLI.
    backgrounds : paths
        Background photo files or folders (a plain gradient when empty).
    """
    from PIL import Image

    from ispa_pose.meshes import load_canonical
    from ispa_train.synthesis import load_backgrounds, sample_viewpoint

    rng = np.random.default_rng(seed)
    start = start or to_client(sample_viewpoint(rng))
    with Image.open(io.BytesIO(reference)) as im:
        ref_rgb = np.asarray(im.convert("RGB"))
    bgs = load_backgrounds(list(backgrounds)) if backgrounds else []
    scene = load_canonical(mesh, up=up, front=front)
    loc = ServiceLocalizer(session, reference, reference_box, symmetry)
    with TemplateRenderer(scene, FRAME_SIZE) as r:
        camera = CameraSimulator(r, bgs, int(rng.integers(0, 2**31)))
        ep = run_episode(
            camera, loc, start, None, tau=tau, max_steps=max_steps, symmetry=symmetry,
            controller=controller, survey=survey, keep_frames=True,
        )  # fmt: skip
    return Simulation(ep, ref_rgb, strip_image(ref_rgb, ep), loc.calls)
