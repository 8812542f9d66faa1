"""Synthetic photos of meshes: viewpoints, lighting, materials, backgrounds, crops.

Used for training data (``ispa_train``) and for evaluation (``ispa-eval``), so that
both draw photos the same way; the two only differ in which meshes and which
background photos they are given.  Deterministic for a given ``numpy`` Generator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ispa_pose.geometry import YFOV_DEG, Viewpoint
from ispa_pose.preprocess import INPUT_SIZE, Box, grid_side, mask_box, square_crop_matrix, warp
from ispa_pose.rendering import LightConfig, TemplateRenderer, backproject

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".webp", ".bmp"}


def sample_viewpoint(rng: np.random.Generator) -> Viewpoint:
    """A viewpoint drawn like PASCAL3D+: azimuth uniform, elevation mostly 0–40°, small tilt."""
    az = rng.uniform(-180.0, 180.0)
    el = float(np.clip(rng.normal(15.0, 12.0), -10.0, 60.0))
    tilt = float(np.clip(rng.normal(0.0, 4.0), -15.0, 15.0))
    return Viewpoint(az, el, tilt)


def sample_light(rng: np.random.Generator) -> LightConfig:
    """Random key-light intensity and direction, random ambient level."""
    d = (rng.uniform(-1, 1), rng.uniform(-1, 0.6), -rng.uniform(0.3, 1.0))
    return LightConfig(intensity=rng.uniform(1.5, 5.0), ambient=rng.uniform(0.15, 0.6), direction=d)


def load_backgrounds(paths: Sequence[str | Path], max_side: int = 640) -> list[np.ndarray]:
    """Read background photos (files or folders of them) as RGB uint8, downscaled."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(f for f in p.rglob("*") if f.suffix.lower() in IMAGE_EXTS)
        elif p.suffix.lower() in IMAGE_EXTS:
            files.append(p)
    out = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None or min(img.shape[:2]) < 32:
            continue
        s = max_side / max(img.shape[:2])
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    if not out:
        raise FileNotFoundError(f"no background photos found in {list(map(str, paths))}")
    return out


def background_patch(
    rng: np.random.Generator, photos: Sequence[np.ndarray], size: int
) -> np.ndarray:
    """A random (size, size, 3) crop of a random photo, or a plain/gradient fill (15%)."""
    if rng.random() < 0.15 or not photos:
        c0, c1 = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
        t = np.linspace(0, 1, size)[:, None, None]
        return (c0 * (1 - t) + c1 * t).astype(np.uint8).repeat(size, axis=1)
    img = photos[int(rng.integers(len(photos)))]
    h, w = img.shape[:2]
    side = int(rng.uniform(0.3, 1.0) * min(h, w))
    y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    patch = cv2.resize(img[y : y + side, x : x + side], (size, size), interpolation=cv2.INTER_AREA)
    return patch[:, ::-1] if rng.random() < 0.5 else patch


def jitter_colors(rng: np.random.Generator, rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Hue/saturation/brightness jitter of the object; sometimes a random flat material."""
    obj = alpha > 0
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(np.float32)
    if rng.random() < 0.3:
        # Replace the texture by a random colour, keeping the shading.
        shade = hsv[..., 2] / 255.0
        hsv[..., 0] = rng.uniform(0, 180)
        hsv[..., 1] = rng.uniform(0, 200)
        hsv[..., 2] = np.clip(shade * rng.uniform(120, 255), 0, 255)
    else:
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-12, 12)) % 180
        hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.6, 1.4), 0, 255)
        hsv[..., 2] = np.clip(hsv[..., 2] * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20), 0, 255)
    out = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)
    return np.where(obj[..., None], out, rgb)


def jitter_box(rng: np.random.Generator, box: Box, amount: float = 0.07) -> Box:
    """Shift and scale a box by a few percent of its size (detector-like box noise)."""
    w, h = box.width, box.height
    cx = (box.x0 + box.x1) / 2 + rng.uniform(-amount, amount) * w
    cy = (box.y0 + box.y1) / 2 + rng.uniform(-amount, amount) * h
    w *= rng.uniform(1 - amount, 1 + amount)
    h *= rng.uniform(1 - amount, 1 + amount)
    return Box(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)


@dataclass(frozen=True)
class Augment:
    """Training-only appearance randomization on top of :func:`synthesize`'s defaults.

    Evaluation never passes one, so the held-out protocol stays what it was.

    Attributes
    ----------
    textures : list of (H, W, 3) uint8
        Surface photos painted over the object (image space, modulated by its shading).
    texture : float
        Probability of painting a texture over the object.
    jpeg : float
        Probability of a JPEG round trip at quality 30–90.
    truncation : float
        Probability of cutting 10–30 % off one side of the crop box (the object runs out
        of the crop, as in real photos).
    """

    textures: Sequence[np.ndarray] = ()
    texture: float = 0.5
    jpeg: float = 0.5
    truncation: float = 0.15


def texture_object(
    rng: np.random.Generator, rgb: np.ndarray, alpha: np.ndarray, textures: Sequence[np.ndarray]
) -> np.ndarray:
    """Paint a random texture patch over the object, keeping the render's shading."""
    size = rgb.shape[0]
    obj = alpha > 0
    if not obj.any() or not textures:
        return rgb
    tex = background_patch(rng, textures, size)
    if rng.random() < 0.5:
        # Rotate the pattern so grain is not always axis-aligned on screen.
        m = cv2.getRotationMatrix2D(
            (size / 2, size / 2), rng.uniform(0, 180), rng.uniform(1.0, 1.5)
        )
        tex = cv2.warpAffine(tex, m, (size, size), borderMode=cv2.BORDER_REFLECT)
    shade = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    shade = shade / max(float(np.percentile(shade[obj], 90)), 1.0)
    out = np.clip(tex.astype(np.float32) * shade[..., None] * rng.uniform(0.8, 1.2), 0, 255)
    return np.where(obj[..., None], out.astype(np.uint8), rgb)


def truncate_box(rng: np.random.Generator, box: Box) -> Box:
    """Cut 10–30 % off one side of a box."""
    f = rng.uniform(0.1, 0.3)
    x0, y0, x1, y1 = box.x0, box.y0, box.x1, box.y1
    side = int(rng.integers(4))
    if side == 0:
        x0 += f * box.width
    elif side == 1:
        x1 -= f * box.width
    elif side == 2:
        y0 += f * box.height
    else:
        y1 -= f * box.height
    return Box(x0, y0, x1, y1)


def jpeg_roundtrip(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Encode and decode as JPEG at a random quality (30–90)."""
    q = int(rng.integers(30, 91))
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
    if not ok:
        return img
    out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img if out is None else out[..., ::-1].copy()


@dataclass
class SyntheticPhoto:
    """A synthetic photo, already cropped to the network input.

    Attributes
    ----------
    crop : (S, S, 3) uint8
        The photo cropped around its (jittered) object box.
    full : (R, R, 3) uint8
        The whole composited photo before cropping.
    box : Box
        The jittered object box in ``full``'s pixels.
    viewpoint : Viewpoint
        The true viewpoint.
    nocs : (3, G, G) float32
        Canonical-frame surface point at each descriptor-grid cell centre of the crop.
    mask : (1, G, G) float32
        1 where the cell centre lies on the object.
    """

    crop: np.ndarray
    full: np.ndarray
    box: Box
    viewpoint: Viewpoint
    nocs: np.ndarray
    mask: np.ndarray


def nocs_grid(
    depth: np.ndarray,
    vp: Viewpoint,
    matrix: np.ndarray,
    yfov_deg: float = YFOV_DEG,
    crop_size: int = INPUT_SIZE,
) -> tuple[np.ndarray, np.ndarray]:
    """Object-frame points at the descriptor-grid cell centres of a ``crop_size``² crop,
    and their mask (of a render with field of view ``yfov_deg``)."""
    size = depth.shape[0]
    pts, m = backproject(depth, vp, yfov_deg)
    xyz = np.zeros((size, size, 3), dtype=np.float32)
    xyz[m] = pts
    valid = m.astype(np.float32)
    grid = grid_side(crop_size)
    cell = crop_size // grid
    centres = (np.arange(grid) * cell + cell // 2).astype(int)
    xyz_c = warp(xyz, matrix, crop_size, nearest=True)[centres][:, centres]
    val_c = warp(valid, matrix, crop_size, nearest=True)[centres][:, centres]
    return xyz_c.transpose(2, 0, 1), val_c[None]


def synthesize(
    rng: np.random.Generator,
    renderer: TemplateRenderer,
    backgrounds: Sequence[np.ndarray],
    vp: Viewpoint | None = None,
    *,
    occlusion: float = 0.25,
    randomize: bool = True,
    augment: Augment | None = None,
    size: int = INPUT_SIZE,
) -> SyntheticPhoto:
    """Render the renderer's current object as a photo: lit, textured, composited, cropped.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of all randomness.
    renderer : TemplateRenderer
        Renders the instance (its size sets the full photo's size).
    backgrounds : list of (H, W, 3) uint8
        Photos to composite over.
    vp : Viewpoint, optional
        The viewpoint; drawn with :func:`sample_viewpoint` when None.
    occlusion : float
        Probability of pasting an occluding patch over part of the object.
    randomize : bool
        Randomize lighting and colours (False renders with the default light).
    augment : Augment, optional
        Training-only extras: textures, JPEG, truncated crops.
    size : int
        Side of the crop (the network input).
    """
    vp = vp or sample_viewpoint(rng)
    renderer.set_light(sample_light(rng) if randomize else LightConfig())
    r = renderer.render(vp)
    if augment is not None and augment.textures and rng.random() < augment.texture:
        rgb = texture_object(rng, r.rgb, r.alpha, augment.textures)
    else:
        rgb = jitter_colors(rng, r.rgb, r.alpha) if randomize else r.rgb
    full = renderer.size
    bg = background_patch(rng, backgrounds, full)
    a = r.alpha[..., None]
    photo = (rgb * a + bg * (1 - a)).astype(np.uint8)
    tight = mask_box(r.alpha) or Box(0, 0, full, full)
    if rng.random() < occlusion:
        w, h = tight.width * rng.uniform(0.2, 0.5), tight.height * rng.uniform(0.2, 0.5)
        x0 = rng.uniform(tight.x0, tight.x1 - w)
        y0 = rng.uniform(tight.y0, tight.y1 - h)
        occ = background_patch(rng, backgrounds, full)
        x0i, y0i, x1i, y1i = int(x0), int(y0), int(x0 + w), int(y0 + h)
        photo[y0i:y1i, x0i:x1i] = occ[y0i:y1i, x0i:x1i]
    if randomize and rng.random() < 0.3:
        photo = cv2.GaussianBlur(photo, (0, 0), rng.uniform(0.5, 1.2))
    if randomize:
        noise = rng.normal(0, rng.uniform(0, 6), photo.shape)
        photo = np.clip(photo + noise, 0, 255).astype(np.uint8)
    if augment is not None and rng.random() < augment.jpeg:
        photo = jpeg_roundtrip(rng, photo)
    box = jitter_box(rng, tight)
    if augment is not None and rng.random() < augment.truncation:
        box = truncate_box(rng, box)
    m = square_crop_matrix(box, size)
    crop = warp(photo, m, size)
    nocs, mask = nocs_grid(r.depth, vp, m, renderer.yfov_deg, size)
    return SyntheticPhoto(crop=crop, full=photo, box=box, viewpoint=vp, nocs=nocs, mask=mask)
