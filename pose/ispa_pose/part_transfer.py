"""Part-segmentation transfer from the aligned template (section 5 of the paper).

After alignment the template is rendered at the estimate with its part labels and its
correspondence descriptors F_b are computed.  Every photo location gets a distribution
over the template's parts: a softmax, over the template's on-object cells, of the
descriptor correlation with the photo's descriptor there plus a spatial prior (the
two images are aligned, so a part can only have moved a little).  Labels are kept
inside the object's mask (GrabCut seeded by the aligned render, cut in a working frame
twice the networks' input and resampled smoothly into the photo's pixels; nothing
farther than a set reach from the render); each pixel takes its most probable part.  The paper also smooths with superpixels (median
label per region); both that and a probability-mass vote per SLIC region are kept as
settings, but neither measured better than per-pixel labels on top of the GrabCut
silhouette (``docs/applications.md``), so the default has no superpixels.  The trivial
baseline — pasting the aligned render's labels — is returned alongside, so the value of
the transfer can be measured.

Everything happens in the network-input crop frame of the photo (160² for the shipped
networks) and is mapped back to the photo's pixels at the end.  ``TransferSettings``
holds the knobs; its defaults are the values chosen by measurement (``python -m
ispa_lab.applications_eval parts``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from ispa_pose.aligner import Aligner, PhotoFeatures
from ispa_pose.geometry import DEFAULT_DISTANCE, Viewpoint
from ispa_pose.preprocess import INPUT_SIZE, Box, mask_box, normalize, square_crop_matrix, warp
from ispa_pose.rendering import TemplateRenderer, render_or_fail

MATCH_GRID = 40
"""Descriptors are upsampled to this grid for matching (4 px cells in the crop)."""


@dataclass(frozen=True)
class TransferSettings:
    """How labels are transferred.

    Attributes
    ----------
    window_px : float
        σ (pixels of a 160² crop, scaled with the networks' input) of the Gaussian
        spatial prior on where a photo location's match may lie in the aligned render.
    temperature : float
        Softmax temperature on descriptor cosine similarity; ``math.inf`` ignores the
        descriptors (each location takes the labels of the render near it).
    silhouette : str
        ``"object"`` (the object's mask cut by :func:`object_mask` in a
        :data:`WORK_SIDE`² working frame — GrabCut seeded by the foreground network where
        the model set has one, else by the aligned render — and resampled smoothly into
        the photo's pixels; labels only inside it), ``"net"`` (the foreground network's
        mask alone, no GrabCut), ``"grabcut"`` (GrabCut in the networks' 160² crop, seeded
        by the render and the box: the earlier default, blocky on large photos and prone
        to spill onto the background), or ``"render"`` (the aligned render's own mask,
        i.e. no segmentation of the photo).
    superpixels : int
        Number of SLIC regions to vote in; 0 labels every pixel on its own.
    vote : str
        ``"mass"`` (part with the most probability in a region) or ``"median"`` (the
        paper's median of per-pixel labels).
    fit_box : bool
        Before matching, stretch the render's label positions so that its object box
        covers the photo silhouette's box (an instance taller or wider than the
        template then gets its parts where they are, not where the template has them).
    """

    window_px: float = 8.0
    temperature: float = 0.05
    silhouette: str = "object"
    superpixels: int = 0
    vote: str = "mass"
    fit_box: bool = False


DEFAULT_SETTINGS = TransferSettings()


@dataclass(frozen=True)
class PartLabels:
    """Transferred part labels.

    Attributes
    ----------
    labels : (H, W) uint8
        0 background, i = part i (``part_names[i-1]``), in the photo's pixels.
    baseline : (H, W) uint8
        The aligned render's labels pasted as they are (no correlation, no silhouette).
    silhouette : (H, W) bool
        The object mask the labels were kept inside.
    render_ms, inference_ms : float
        Time spent rendering the template and running the correspondence network.
    """

    labels: np.ndarray
    baseline: np.ndarray
    silhouette: np.ndarray
    render_ms: float = 0.0
    inference_ms: float = 0.0


def _upsample(desc: np.ndarray, size: int) -> np.ndarray:
    """(d, h, w) descriptors → (size², d), bilinear, re-normalized."""
    d = desc.shape[0]
    up = cv2.resize(desc.transpose(1, 2, 0), (size, size), interpolation=cv2.INTER_LINEAR)
    up = up.reshape(size * size, d)
    return up / np.maximum(np.linalg.norm(up, axis=1, keepdims=True), 1e-6)


def grabcut_silhouette(
    crop_rgb: np.ndarray, prior: np.ndarray, box: np.ndarray | None = None, iterations: int = 3
) -> np.ndarray:
    """Object mask of a crop by GrabCut, seeded with the aligned render's mask.

    The render's eroded interior is foreground, its dilated surroundings probable
    foreground, the rest probable background; the crop border and, when ``box`` (a
    (S, S) bool mask of the object box) is given, everything outside the box are
    definite background.
    """
    mask = np.full(prior.shape, cv2.GC_PR_BGD, np.uint8)
    k = np.ones((5, 5), np.uint8)
    inner = cv2.erode(prior.astype(np.uint8), k, iterations=2) > 0
    near = cv2.dilate(prior.astype(np.uint8), k, iterations=3) > 0
    mask[near] = cv2.GC_PR_FGD
    mask[inner] = cv2.GC_FGD if inner.sum() > 50 else cv2.GC_PR_FGD
    if box is not None:
        mask[~box] = cv2.GC_BGD
    border = 3
    mask[:border], mask[-border:], mask[:, :border], mask[:, -border:] = (cv2.GC_BGD,) * 4
    cut = grabcut(crop_rgb, mask, iterations)
    return prior.astype(bool) if cut is None else cut


def grabcut(image: np.ndarray, seeds: np.ndarray, iterations: int = 3) -> np.ndarray | None:
    """GrabCut from ``seeds`` (a GC_* label per pixel, refined in place): the foreground
    mask, or None when it cannot run (no foreground or no background seed, or OpenCV
    refuses the image)."""
    fg = (seeds == cv2.GC_PR_FGD) | (seeds == cv2.GC_FGD)
    bg = (seeds == cv2.GC_PR_BGD) | (seeds == cv2.GC_BGD)
    if not fg.any() or not bg.any():
        return None
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # GrabCut seeds its colour models with k-means on OpenCV's (thread-local) RNG: seed
    # it, so that the same photo always gets the same mask (TransferParts is idempotent,
    # and measurements repeat).
    cv2.setRNGSeed(0)
    try:
        cv2.grabCut(np.ascontiguousarray(image), seeds, (0, 0, 1, 1), bgd, fgd, iterations,
                    cv2.GC_INIT_WITH_MASK)  # fmt: skip
    except cv2.error:
        return None
    return (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)


WORK_SIDE = 320
"""Side of the square working frame the object's mask is cut in, pixels: the photo's
crop at twice the networks' input, so that thin parts (legs, spindles) keep a few
pixels; the mask is then resampled smoothly into the photo's own pixels."""
REACH = 0.12
"""How far (a share of the working frame) the object may reach beyond the aligned
render: farther is definite background (the render is where the object is)."""


FOREGROUND_SIDE = 128
"""Input side of the foreground network (``ispa_train.foreground``)."""


def foreground_input(rgb: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """The foreground network's input, for training and serving alike: (N, 4, S, S)
    float32 from (N, S, S, 3) uint8 crops, scaled as the correspondence network's
    (:func:`~ispa_pose.preprocess.normalize`), and (N, S, S) priors in [0, 1]."""
    x = (rgb.astype(np.float32) - 127.0) / 128.0
    return np.concatenate([x.transpose(0, 3, 1, 2), prior[:, None].astype(np.float32)], 1)


def foreground_probability(
    aligner: Aligner, crop_rgb: np.ndarray, prior: np.ndarray
) -> np.ndarray | None:
    """The foreground network's probability that each pixel of the photo's crop is the
    object, given the aligned render's alpha in the same crop (``prior``, [0, 1]); None
    when the model set has no such network. Same side as the crop."""
    if not aligner.has_foreground:
        return None
    side = crop_rgb.shape[0]
    s = FOREGROUND_SIDE
    rgb = cv2.resize(crop_rgb, (s, s), interpolation=cv2.INTER_AREA)
    pr = cv2.resize(prior.astype(np.float32), (s, s), interpolation=cv2.INTER_AREA)
    x = foreground_input(rgb[None], pr[None])
    logit = aligner.runner.run("foreground", {"image": x})["logit"][0, 0]
    prob = 1.0 / (1.0 + np.exp(-logit))
    return cv2.resize(prob.astype(np.float32), (side, side), interpolation=cv2.INTER_LINEAR)


def object_mask(
    rgb: np.ndarray,
    pf: PhotoFeatures,
    prior: np.ndarray,
    matrix: np.ndarray,
    probability: np.ndarray | None = None,
    refine: bool = True,
) -> np.ndarray:
    """The object's mask in the working frame (``matrix``: photo → working frame),
    GrabCut seeded by the aligned render's alpha there (``prior``).

    The render's eroded interior is foreground, its dilated surroundings probable
    foreground, a ring around them probable background, and what lies farther than
    :data:`REACH` from the render, outside the photo or outside its crop definite
    background: the mask cannot spill onto a floor or a wall far from the object.

    With the foreground network's ``probability`` (same frame) the seeds are its answer
    instead (sure above 0.9 or below 0.1, probable either side of 0.5), and ``refine``
    False takes it as it is, without GrabCut.
    """
    side = prior.shape[0]
    crop = cv2.warpAffine(rgb, matrix, (side, side), flags=cv2.INTER_AREA
                          if matrix[0, 0] < 1.0 else cv2.INTER_LINEAR)  # fmt: skip
    h, w = pf.shape
    inside = (
        cv2.warpAffine(np.ones((h, w), np.uint8), matrix, (side, side), flags=cv2.INTER_NEAREST) > 0
    )
    k = max(3, side // 64) | 1
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    if probability is not None:
        if not refine:
            return (probability > 0.5) & inside
        obj = (probability > 0.5).astype(np.uint8)
        mask = np.full((side, side), cv2.GC_BGD, np.uint8)
        mask[probability > 0.1] = cv2.GC_PR_BGD
        mask[probability > 0.5] = cv2.GC_PR_FGD
        mask[probability > 0.9] = cv2.GC_FGD
    else:
        obj = (prior > 0.5).astype(np.uint8)
        if obj.sum() < 20:
            return obj.astype(bool)
        reach = max(3, int(REACH * side)) | 1
        far = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (reach, reach))
        mask = np.full((side, side), cv2.GC_BGD, np.uint8)
        mask[cv2.dilate(obj, far) > 0] = cv2.GC_PR_BGD
        mask[cv2.dilate(obj, ker, iterations=2) > 0] = cv2.GC_PR_FGD
        core = cv2.erode(obj, ker, iterations=2) > 0
        mask[core] = cv2.GC_FGD if core.sum() > 50 else cv2.GC_PR_FGD
    mask[~inside] = cv2.GC_BGD
    if obj.sum() < 20:
        return obj.astype(bool) & inside
    cut = grabcut(crop, mask)
    if cut is None:
        return obj.astype(bool)
    fg = cut.astype(np.uint8)
    # Keep the pieces that touch the render (GrabCut also takes look-alike background
    # blobs inside the reach).
    n, comp = cv2.connectedComponents(fg)
    if n > 2:
        touching = np.unique(comp[(fg > 0) & (cv2.dilate(obj, ker) > 0)])
        fg = np.isin(comp, touching[touching > 0]).astype(np.uint8)
    return fg > 0


def to_photo_mask(mask: np.ndarray, matrix: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A working-frame mask in the photo's pixels, resampled smoothly (a curve, not a
    staircase of working pixels, on photos far larger than the working frame)."""
    h, w = shape
    inv = cv2.invertAffineTransform(matrix)
    soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 0.7)
    return cv2.warpAffine(soft, inv, (w, h), flags=cv2.INTER_LINEAR, borderValue=0) > 0.5


def _slic(rgb: np.ndarray, keep: np.ndarray, n: int) -> np.ndarray:
    """SLIC regions inside ``keep`` (−1 outside), (S, S) int."""
    from skimage.segmentation import slic

    if keep.sum() < 2:
        return np.full(keep.shape, -1, np.int64)
    seg = slic(rgb, n_segments=n, compactness=10.0, start_label=0, mask=keep)
    return np.where(keep, seg, -1)


def region_vote(probs: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Per region of ``seg`` (≥ 0), the label with the most probability mass.

    Parameters
    ----------
    probs : (S, S, L) float
        Per-pixel label probabilities (label 0 = background column, unused).
    seg : (S, S) int
        Region index per pixel, −1 = not in any region.

    Returns
    -------
    (S, S) uint8, 0 where ``seg`` < 0.
    """
    out = np.zeros(seg.shape, np.uint8)
    inside = seg >= 0
    if not inside.any():
        return out
    ids = seg[inside]
    n = int(ids.max()) + 1
    mass = np.zeros((n, probs.shape[-1]))
    for c in range(1, probs.shape[-1]):
        mass[:, c] = np.bincount(ids, weights=probs[..., c][inside], minlength=n)
    out[inside] = np.argmax(mass[:, 1:], axis=1)[ids] + 1
    return out


def region_median(labels: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Per region of ``seg`` (≥ 0), the median of the non-zero labels (the paper's rule)."""
    out = np.zeros(seg.shape, np.uint8)
    for s in np.unique(seg[seg >= 0]):
        region = seg == s
        vals = labels[region]
        vals = vals[vals > 0]
        out[region] = int(np.median(vals)) if len(vals) else 0
    return out


def label_probabilities(
    desc_a: np.ndarray,
    desc_b: np.ndarray,
    parts_b: np.ndarray,
    n_labels: int,
    settings: TransferSettings,
    fit: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Per crop pixel, the distribution over part labels of its matches in the render.

    Parameters
    ----------
    desc_a, desc_b : (d, g, g) float
        Descriptors of the photo crop and of the render crop.
    parts_b : (S, S) uint8
        Part labels of the render crop (0 off the object).
    n_labels : int
        Number of labels including background (probabilities have this many columns).
    settings : TransferSettings
    fit : ((2,) float, (2,) float), optional
        Scale and shift applied to render positions (x, y) before the spatial prior.

    Returns
    -------
    (S, S, n_labels) float32; column 0 is 0 (matches are only among object cells), and
    all zeros when the render has no object cell.
    """
    g = MATCH_GRID
    size = parts_b.shape[0]  # the crop side (the networks' input)
    lab_b = cv2.resize(parts_b, (g, g), interpolation=cv2.INTER_NEAREST).reshape(-1)
    on_b = lab_b > 0
    probs = np.zeros((g * g, n_labels), np.float32)
    if not on_b.any():
        return np.zeros((size, size, n_labels), np.float32)
    cell = size / g
    window = settings.window_px * size / INPUT_SIZE  # tuned in a 160² crop
    yy, xx = np.mgrid[0:g, 0:g]
    pos = (np.stack([xx.reshape(-1), yy.reshape(-1)], 1) + 0.5) * cell
    pos_b = pos[on_b] if fit is None else pos[on_b] * fit[0] + fit[1]
    d2 = ((pos[:, None, :] - pos_b[None, :, :]) ** 2).sum(-1)
    logit = -d2 / (2.0 * window**2)
    if math.isfinite(settings.temperature):
        sim = _upsample(desc_a, g) @ _upsample(desc_b, g)[on_b].T  # (g², n_b)
        logit = logit + sim / settings.temperature
    logit -= logit.max(axis=1, keepdims=True)
    w = np.exp(logit)
    w /= w.sum(axis=1, keepdims=True)
    for c in range(1, n_labels):
        probs[:, c] = w[:, lab_b[on_b] == c].sum(axis=1)
    return cv2.resize(
        probs.reshape(g, g, n_labels), (size, size), interpolation=cv2.INTER_LINEAR
    ).reshape(size, size, n_labels)


def box_fit(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-axis scale and shift taking ``source``'s object box onto ``target``'s.

    Boxes span the 2nd to 98th percentile of each mask's pixel coordinates (so a stray
    blob does not stretch them); None when either mask is (nearly) empty.
    """
    boxes = []
    for m in (source, target):
        ys, xs = np.nonzero(m)
        if len(xs) < 50:
            return None
        lo = np.array([np.percentile(xs, 2), np.percentile(ys, 2)])
        hi = np.array([np.percentile(xs, 98), np.percentile(ys, 98)]) + 1
        boxes.append((lo, hi))
    (s_lo, s_hi), (t_lo, t_hi) = boxes
    scale = (t_hi - t_lo) / np.maximum(s_hi - s_lo, 1.0)
    return scale, t_lo - s_lo * scale


def transfer_parts(
    aligner: Aligner,
    renderer: TemplateRenderer,
    rgb: np.ndarray,
    pf: PhotoFeatures,
    viewpoint: Viewpoint,
    n_parts: int,
    settings: TransferSettings = DEFAULT_SETTINGS,
) -> PartLabels:
    """Transfer the template's part labels onto the photo.

    Parameters
    ----------
    aligner : Aligner
        For the correspondence network.
    renderer : TemplateRenderer
        The session's renderer (its template carries part labels).
    rgb : (H, W, 3) uint8
        The photo.
    pf : PhotoFeatures
        F_a and the crop of the photo (from :meth:`Aligner.photo_features`).
    viewpoint : Viewpoint
        The aligned viewpoint (tilt included; distance is ignored, the render is cropped
        to its own box like every template render).
    n_parts : int
        Number of parts of the template (labels are 1..n_parts).
    settings : TransferSettings
    """
    if settings.silhouette not in ("object", "net", "grabcut", "render") or settings.vote not in (
        "mass",
        "median",
    ):
        raise ValueError(f"unknown transfer settings {settings}")
    t0 = time.perf_counter()
    vp = Viewpoint(viewpoint.azimuth, viewpoint.elevation, viewpoint.tilt, DEFAULT_DISTANCE)
    r = render_or_fail(renderer, vp, parts=True)
    assert r.parts is not None
    t1 = time.perf_counter()
    # The render, cropped to its own box exactly as the loop crops it, is both the source
    # of the descriptors F_b and the pasted baseline (same tilt as the estimate).
    tbox = mask_box(r.alpha) or Box(0, 0, r.alpha.shape[1], r.alpha.shape[0])
    size = aligner.input_size
    m_t = square_crop_matrix(tbox, size)
    paste = warp(r.parts, m_t, size, nearest=True)
    paste_alpha = warp(r.alpha, m_t, size, nearest=True) > 0.5
    paste = np.where(paste_alpha, paste, 0).astype(np.uint8)
    n_labels = n_parts + 1
    need_desc = math.isfinite(settings.temperature)
    t2 = time.perf_counter()
    if need_desc:
        image = normalize(warp(r.rgb, m_t, size))
        fb = aligner.runner.run("correspondence", {"image": image[None]})["descriptors"][0]
    t3 = time.perf_counter()
    crop_rgb = warp(rgb, pf.matrix, size)
    sil_w = m_w = None
    if settings.silhouette in ("object", "net"):
        work = WORK_SIDE / size
        m_w = pf.matrix * work
        prob = foreground_probability(aligner, crop_rgb, warp(r.alpha, m_t, size))
        prob_w = None
        if prob is not None:
            prob_w = cv2.resize(prob, (WORK_SIDE, WORK_SIDE), interpolation=cv2.INTER_LINEAR)
        sil_w = object_mask(
            rgb, pf, warp(r.alpha, m_t * work, WORK_SIDE), m_w, prob_w,
            refine=settings.silhouette == "object",
        )  # fmt: skip
        sil = cv2.resize(sil_w.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA) > 0.5
    elif settings.silhouette == "grabcut":
        h, w = pf.shape
        inside = warp(np.ones((h, w), np.uint8), pf.matrix, size, nearest=True) > 0
        sil = grabcut_silhouette(crop_rgb, paste_alpha, inside)
    else:
        sil = paste_alpha.copy()
    fit = box_fit(paste_alpha, sil) if settings.fit_box else None
    probs = label_probabilities(
        pf.descriptors[0], fb if need_desc else pf.descriptors[0], paste, n_labels, settings, fit
    )
    empty = not probs[..., 1:].any()  # nothing rendered: nothing to transfer

    def crop_labels() -> np.ndarray:
        """Labels in the crop frame: a vote per superpixel, or per pixel."""
        if settings.superpixels > 0:
            seg = _slic(crop_rgb, sil, settings.superpixels)
        else:
            seg = np.where(sil, np.arange(sil.size).reshape(sil.shape), -1)
        if settings.vote == "mass" or settings.superpixels == 0:
            return region_vote(probs, seg)
        per_pixel = (np.argmax(probs[..., 1:], axis=-1) + 1).astype(np.uint8)
        return region_median(per_pixel, seg)

    # Back to the photo's pixels.
    h, w = pf.shape
    inv = cv2.invertAffineTransform(pf.matrix)

    def to_photo(img: np.ndarray, matrix: np.ndarray = inv) -> np.ndarray:
        return cv2.warpAffine(img, matrix, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)

    if sil_w is not None and m_w is not None:
        # Labels decided in the working frame (probabilities resampled smoothly), kept
        # inside the object's mask at the photo's resolution.
        silhouette = to_photo_mask(sil_w, m_w, (h, w))
        if settings.superpixels == 0:
            up = cv2.resize(probs, (WORK_SIDE, WORK_SIDE), interpolation=cv2.INTER_LINEAR)
            up = up.reshape(WORK_SIDE, WORK_SIDE, -1)
            labels_w = (np.argmax(up[..., 1:], axis=-1) + 1).astype(np.uint8)
        else:
            labels_w = cv2.resize(crop_labels(), (WORK_SIDE, WORK_SIDE),
                                  interpolation=cv2.INTER_NEAREST)  # fmt: skip
        labels_w = np.where(sil_w, labels_w, 0).astype(np.uint8)
        grown = cv2.dilate(labels_w, np.ones((3, 3), np.uint8))  # the mask's resampled rim
        labels_w = np.where(labels_w > 0, labels_w, grown).astype(np.uint8)
        labels = to_photo(labels_w, cv2.invertAffineTransform(m_w))
        labels = np.where(silhouette, labels, 0).astype(np.uint8)
    else:
        labels = to_photo(crop_labels())
        silhouette = to_photo(sil.astype(np.uint8)) > 0
    if empty:
        labels[:] = 0
    return PartLabels(
        labels=labels,
        baseline=to_photo(paste),
        silhouette=silhouette,
        render_ms=(t1 - t0) * 1000,
        inference_ms=(t3 - t2) * 1000,
    )
