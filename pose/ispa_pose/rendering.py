"""Offscreen rendering of templates and meshes with pyrender.

One :class:`TemplateRenderer` per session: it owns its own OpenGL context and its own
``pyrender.Scene`` (two renderers cannot share one scene).  It is safe to use from a
thread pool as long as one thread at a time uses a given renderer (a lock enforces
it): the context is made current before each frame and released after, so the next
frame may come from another thread.  Closing one renderer never touches the others
(pyrender's EGL ``delete_context`` calls ``eglTerminate`` on the process-wide display;
we destroy only our own context instead).

The OpenGL platform is chosen once per process: ``PYOPENGL_PLATFORM`` if set, else EGL
if a probe frame renders in a subprocess, else OSMesa; :class:`RendererUnavailable`
if neither works.  Alpha is taken from the depth buffer on every platform because
OSMesa ignores the RGBA flag.
"""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh

# The camera model (field of view, intrinsics, projection) lives in geometry; these two are
# re-exported for ispa_train.synthesis, which imports them from here.
from ispa_pose.geometry import YFOV_DEG, Viewpoint, backproject, camera_pose, project  # noqa: F401

if TYPE_CHECKING:
    from ispa_pose.templates import Template

TEMPLATE_BACKGROUND = (128, 128, 128)
"""Default background: mid-grey, so dark and light parts of a template both stand out."""

TEMPLATE_MULTISAMPLE = 0
"""MSAA samples of template renders (what the networks compare photos against).

pyrender always renders 4× multisampled; on llvmpipe that costs 1.9–3.2× the frame time
of a single-sampled render (192², ``ispa-bench-render --sizes 192 --multisample 4 0``:
chair 24.6 → 9.1 ms, sofa 32.6 → 10.4, table 8.9 → 4.8, bed 65.2 → 21.1) and changes
only pixels at edges.
The template grid the networks train on is rendered the same way
(:mod:`ispa_train.dataset`)."""
PHOTO_MULTISAMPLE = 4
"""MSAA samples of synthetic photos (bare scenes): anti-aliased like a camera's image."""
PYRENDER_MULTISAMPLE = 4
"""pyrender's own, fixed MSAA: what feature caches, checkpoints and model manifests that
do not record their template samples were made with."""
_MSAA_LOCK = threading.Lock()

_PLATFORM_LOCK = threading.Lock()
_PLATFORM: str | None = None
PROBE_TIMEOUT_ENV = "ISPA_RENDER_PROBE_TIMEOUT_S"
"""How long one platform's probe (a subprocess drawing an 8×8 frame) may take, seconds.

It takes about 2 s (measured on 2 cores beside a training run). Default 60; a process
starved of CPU can need more (one started with ``nice -n 19`` beside that training run, whose
probe inherits the priority, was seen past 60 s)."""
DEFAULT_PROBE_TIMEOUT_S = 60.0
_PROBE = (
    "import pyrender, numpy as np, trimesh;"
    "r = pyrender.OffscreenRenderer(8, 8);"
    "s = pyrender.Scene(); s.add(pyrender.Mesh.from_trimesh(trimesh.creation.box()));"
    "c = np.eye(4); c[2, 3] = 3; s.add(pyrender.PerspectiveCamera(yfov=1.0), pose=c);"
    "r.render(s)"
)


log = logging.getLogger(__name__)


class RendererUnavailable(RuntimeError):
    """Neither EGL nor OSMesa could create an OpenGL context."""


class RenderFailed(RuntimeError):
    """A session's renderer raised while drawing a frame (context lost, driver error).

    Raised by :func:`render_or_fail` from whatever the renderer raised; the server drops
    the session so that its next call builds a fresh renderer.
    """


class RenderTimedOut(RenderFailed):
    """A frame did not come back within the render timeout (a driver that hangs)."""


def render_or_fail(renderer: Any, vp: Viewpoint, **kw: Any) -> RenderResult:
    """``renderer.render(vp, **kw)``, with any failure turned into :class:`RenderFailed`."""
    try:
        result: RenderResult = renderer.render(vp, **kw)
    except RenderFailed:
        raise
    except Exception as exc:
        raise RenderFailed(f"rendering failed: {type(exc).__name__}") from exc
    return result


class WatchedRenderer:
    """A session's renderer whose frames run on its own thread under a deadline.

    A render that never returns (a GPU or driver that stopped answering) would otherwise
    hold its RPC thread and its session forever.  Here the caller waits at most
    ``timeout_s``; then :class:`RenderTimedOut` is raised, the renderer refuses further
    frames, and the server drops the session (its next call rebuilds a fresh renderer).
    The stuck thread cannot be killed: the inner renderer is closed if and when its
    frame finally returns.

    The OpenGL context can move between threads because :class:`TemplateRenderer`
    releases it after every frame.  Costs one thread hand-over per frame (tens of µs
    against a 5–100 ms render).

    Parameters
    ----------
    inner : TemplateRenderer (or anything with ``render`` and ``close``)
    timeout_s : float
    """

    def __init__(self, inner: Any, timeout_s: float) -> None:
        self.inner = inner
        self.timeout_s = timeout_s
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="render")
        self._stuck: Any = None  # the future of a frame that timed out
        self._lock = threading.Lock()

    def render(self, vp: Viewpoint, **kw: Any) -> RenderResult:
        """``inner.render(vp, **kw)`` on the render thread, or :class:`RenderTimedOut`."""
        with self._lock:
            if self._stuck is not None:
                raise RenderTimedOut("the renderer is stuck in an earlier frame")
            future = self._pool.submit(self.inner.render, vp, **kw)
        try:
            result: RenderResult = future.result(timeout=self.timeout_s)
        except FutureTimeout:
            with self._lock:
                self._stuck = future
            raise RenderTimedOut(f"a frame took longer than {self.timeout_s:g} s") from None
        return result

    def close(self) -> None:
        """Close now, or — when a frame is stuck — as soon as that frame returns."""
        with self._lock:
            stuck = self._stuck
        self._pool.shutdown(wait=stuck is None)
        if stuck is None:
            self.inner.close()
        else:
            log.warning("closing a renderer whose frame is stuck; it closes when the frame returns")
            stuck.add_done_callback(lambda _f: self.inner.close())

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def select_platform() -> str:
    """Choose the OpenGL platform for this process ("egl" or "osmesa") and set it.

    Must run before OpenGL is first imported; later calls return the cached choice.
    """
    global _PLATFORM
    with _PLATFORM_LOCK:
        if _PLATFORM is not None:
            return _PLATFORM
        wanted = os.environ.get("PYOPENGL_PLATFORM")
        candidates = [wanted] if wanted else ["egl", "osmesa"]
        timeout_s = probe_timeout_s()
        errors = []
        timed_out = 0
        for name in candidates:
            env = {**os.environ, "PYOPENGL_PLATFORM": name}
            try:
                proc = subprocess.run(
                    [sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=timeout_s
                )
            except subprocess.TimeoutExpired:
                errors.append(f"{name}: the probe did not finish within {timeout_s:g} s")
                timed_out += 1
                continue
            if proc.returncode == 0:
                os.environ["PYOPENGL_PLATFORM"] = name
                _PLATFORM = name
                return name
            tail = proc.stderr.decode(errors="replace").strip().splitlines()[-1:]
            errors.append(f"{name}: {tail[0] if tail else 'failed'}")
        if timed_out == len(candidates):
            hint = f"Is the machine busy? {PROBE_TIMEOUT_ENV} gives the probe longer."
        else:
            hint = "Install libegl1 libegl-mesa0 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa)."
        raise RendererUnavailable(
            "no offscreen OpenGL platform works (" + "; ".join(errors) + "). " + hint
        )


def probe_timeout_s() -> float:
    """The platform probe's time limit: ``ISPA_RENDER_PROBE_TIMEOUT_S`` or 60 s."""
    raw = os.environ.get(PROBE_TIMEOUT_ENV, "").strip()
    if not raw:
        return DEFAULT_PROBE_TIMEOUT_S
    try:
        value = float(raw)
    except ValueError:
        value = 0.0
    if not 0 < value < math.inf:  # NaN fails too
        raise ValueError(f"{PROBE_TIMEOUT_ENV} must be a positive number of seconds, not {raw!r}")
    return value


@dataclass(frozen=True)
class LightConfig:
    """Lighting of a render.

    Attributes
    ----------
    intensity : float
        Directional light (attached to the camera, pointing along its view) intensity.
    ambient : float
        Ambient light level in [0, 1].
    direction : (3,) float
        Key light direction in camera coordinates (x right, y up, −z forward).
    """

    intensity: float = 3.0
    ambient: float = 0.35
    direction: tuple[float, float, float] = (-0.3, -0.5, -1.0)


@dataclass
class RenderResult:
    """One rendered frame.

    Attributes
    ----------
    rgb : (H, W, 3) uint8
    alpha : (H, W) float32
        1 on the object, 0 on the background.
    depth : (H, W) float32
        Distance along the optical axis in template units (the unit-diagonal frame;
        read "metres" for a 1 m object), 0 on the background.
    parts : (H, W) uint8 or None
        Part index per pixel (0 background, i = part i), when requested.
    """

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    parts: np.ndarray | None = None


def drop_unusable_texture(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A textured mesh without per-vertex UVs gets its material's flat colour instead.

    pyrender would compile a texturing shader with no UV attribute and fail.
    """
    vis = mesh.visual
    if isinstance(vis, trimesh.visual.TextureVisuals) and (
        vis.uv is None or len(vis.uv) != len(mesh.vertices)
    ):
        color = np.asarray(vis.material.main_color, dtype=np.uint8)
        mesh = mesh.copy()
        mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=color)
    return mesh


@dataclass
class _Object:
    nodes: list[Any] = field(default_factory=list)
    face_centroids: np.ndarray | None = None
    face_parts: np.ndarray | None = None
    tree: Any = None


class TemplateRenderer:
    """Renders one object (a template or any canonical mesh) offscreen.

    Parameters
    ----------
    obj : Template or trimesh.Scene
        What to render, already in the canonical frame.
    size : int
        Output images are ``size``×``size`` pixels.
    light : LightConfig
        Initial lighting (see :meth:`set_light`).
    background : (3,) int
        RGB of the background, 0–255.
    warmup : bool
        Render one frame on creation so shader compilation is paid up front.
    multisample : int, optional
        MSAA samples (0 = off).  Default: :data:`TEMPLATE_MULTISAMPLE` for a
        :class:`~ispa_pose.templates.Template`, :data:`PHOTO_MULTISAMPLE` for a bare
        scene (a synthetic photo).
    yfov_deg : float
        Vertical field of view.  Templates are rendered (and trained) at
        :data:`YFOV_DEG`; a synthetic photo may take a wider lens, as a phone has.
    """

    def __init__(
        self,
        obj: Template | trimesh.Scene,
        size: int = 160,
        *,
        light: LightConfig | None = None,
        background: tuple[int, int, int] = TEMPLATE_BACKGROUND,
        warmup: bool = True,
        multisample: int | None = None,
        yfov_deg: float = YFOV_DEG,
    ) -> None:
        select_platform()
        # pyrender imports pyglet, which otherwise looks for X11 libraries.
        os.environ.setdefault("PYGLET_HEADLESS", "true")
        import pyrender  # after select_platform: PyOpenGL binds its platform on import

        self._pyrender = pyrender
        self.size = int(size)
        self._lock = threading.Lock()
        self._closed = False
        self._background = np.asarray(background, dtype=np.uint8)
        self._scene = pyrender.Scene(bg_color=np.array([*background, 0], dtype=np.float64) / 255.0)
        self.yfov_deg = float(yfov_deg)
        """Vertical field of view (degrees); templates keep :data:`YFOV_DEG`."""
        self._camera = self._scene.add(
            pyrender.PerspectiveCamera(yfov=np.radians(self.yfov_deg), znear=0.05, zfar=20.0),
            pose=np.eye(4),
        )
        self._ambient = 0.0
        self._light = pyrender.DirectionalLight(color=np.ones(3), intensity=3.0)
        self._light_node = self._scene.add(self._light, pose=np.eye(4), parent_node=self._camera)
        self._object = _Object()
        if multisample is None:
            multisample = (
                PHOTO_MULTISAMPLE if isinstance(obj, trimesh.Scene) else TEMPLATE_MULTISAMPLE
            )
        self.multisample = int(multisample)
        self._renderer = pyrender.OffscreenRenderer(self.size, self.size)
        self._patch_platform()
        self._set_multisample(self.multisample)
        self._draw_in_order()
        self.set_light(light or LightConfig())
        self.set_object(obj)
        self.warmup_seconds = 0.0
        if warmup:
            t0 = time.perf_counter()
            self.render(Viewpoint(30.0, 15.0, 0.0))
            self.warmup_seconds = time.perf_counter() - t0

    def _patch_platform(self) -> None:
        """Make the context releasable between threads and deletable without eglTerminate."""
        platform = self._renderer._platform
        if type(platform).__name__ != "EGLPlatform":
            return
        from OpenGL import EGL

        def make_uncurrent() -> None:
            EGL.eglMakeCurrent(
                platform._egl_display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT
            )

        def delete_context() -> None:
            if platform._egl_display is not None and platform._egl_context is not None:
                make_uncurrent()
                EGL.eglDestroyContext(platform._egl_display, platform._egl_context)
            platform._egl_context = None
            platform._egl_display = None

        platform.make_uncurrent = make_uncurrent
        platform.delete_context = delete_context
        make_uncurrent()

    def _draw_in_order(self) -> None:
        """Draw the object's meshes in the order they were added, whatever the process.

        pyrender draws equally distant meshes (ours all sit at the origin) in the order of
        a ``set`` of nodes, i.e. of their memory addresses, which differs from process to
        process; where two meshes' faces are coplanar the first drawn wins the depth test,
        so the same frame came out different in the odd pixel from run to run.  This
        renderer's instance gets pyrender's ordering (solid before transparent, far to
        near) with ties broken by the order of :meth:`set_object`.
        """
        inner = self._renderer._renderer

        def sorted_mesh_nodes(scene: Any) -> list[Any]:
            order = {n: i for i, n in enumerate(self._object.nodes)}
            cam = scene.get_pose(scene.main_camera_node)[:3, 3]

            def key(n: Any) -> tuple[bool, float, int]:
                far = float(np.linalg.norm(scene.get_pose(n)[:3, 3] - cam))
                return (bool(n.mesh.is_transparent), -far, order.get(n, len(order)))

            return sorted(scene.mesh_nodes, key=key)

        inner._sorted_mesh_nodes = sorted_mesh_nodes

    def _set_multisample(self, samples: int) -> None:
        """Make the framebuffer pyrender creates on the first frame ``samples``× multisampled.

        pyrender hard-codes 4 samples in ``Renderer._configure_main_framebuffer``; this
        renderer's instance gets a wrapper that creates the same buffers with ``samples``
        (0 = a plain single-sampled buffer; the resolve blit is then a copy).
        """
        if samples == PYRENDER_MULTISAMPLE:
            return
        import pyrender.renderer as pr

        inner = self._renderer._renderer
        configure = inner._configure_main_framebuffer

        def configure_with_samples() -> None:
            size = (inner.viewport_width, inner.viewport_height)
            if inner._main_fb is not None and inner._main_fb_dims == size:
                configure()  # created already at this size (called every frame)
                return
            # First frame, or a frame of another size (render(size=...)): pyrender makes
            # new buffers, which must get our samples too.
            with _MSAA_LOCK:  # the GL function is swapped module-wide while it runs
                real = pr.glRenderbufferStorageMultisample
                pr.glRenderbufferStorageMultisample = lambda target, _n, *a: real(
                    target, samples, *a
                )
                try:
                    configure()
                finally:
                    pr.glRenderbufferStorageMultisample = real

        inner._configure_main_framebuffer = configure_with_samples

    def set_object(
        self, obj: Template | trimesh.Scene, *, face_parts: np.ndarray | None = None
    ) -> None:
        """Replace the rendered object.

        Parameters
        ----------
        obj : Template or trimesh.Scene
            A template (its part labels come along) or a canonical scene.
        face_parts : (n_faces,) uint8, optional
            Part label per face of the scene's geometries in order, for a bare scene.
        """
        pyrender = self._pyrender
        if isinstance(obj, trimesh.Scene):
            scene, parts = obj, face_parts
        else:
            scene, parts = obj.load_scene(), obj.face_parts()
        with self._lock:
            for n in self._object.nodes:
                self._scene.remove_node(n)
            nodes = []
            centroids = []
            for g in scene.geometry.values():
                if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
                    continue
                mesh = pyrender.Mesh.from_trimesh(drop_unusable_texture(g), smooth=False)
                nodes.append(self._scene.add(mesh))
                centroids.append(g.triangles_center)
            all_centroids = np.concatenate(centroids)
            self._object = _Object(nodes=nodes, face_centroids=all_centroids)
            if parts is not None:
                if len(parts) != len(all_centroids):
                    raise ValueError(f"{len(parts)} part labels for {len(all_centroids)} faces")
                self._object.face_parts = np.asarray(parts, dtype=np.uint8)

    def set_light(self, light: LightConfig) -> None:
        """Change the lighting for the next frames."""
        d = np.asarray(light.direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        # A directional light shines down its node's −z axis: build a frame with −z = d.
        z = -d
        x = np.cross([0.0, 1.0, 0.0], z)
        if np.linalg.norm(x) < 1e-6:
            x = np.array([1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        with self._lock:
            self._light.intensity = float(light.intensity)
            self._scene.set_pose(self._light_node, pose)
            self._scene.ambient_light = np.full(3, float(light.ambient))

    def set_yfov(self, yfov_deg: float) -> None:
        """Change the vertical field of view (degrees) for the next frames."""
        if not 1.0 <= yfov_deg <= 120.0:
            raise ValueError(f"field of view {yfov_deg}° outside [1, 120]")
        with self._lock:
            self.yfov_deg = float(yfov_deg)
            self._camera.camera.yfov = np.radians(self.yfov_deg)

    @property
    def resizable(self) -> bool:
        """Whether :meth:`render` can draw one frame at another ``size`` (EGL can; OSMesa
        would have to rebuild its context, losing this renderer's settings)."""
        return bool(self._renderer._platform.supports_framebuffers())

    def render(
        self, vp: Viewpoint, *, parts: bool = False, size: int | None = None
    ) -> RenderResult:
        """Render the object at a viewpoint.

        Parameters
        ----------
        vp : Viewpoint
            Camera viewpoint (PASCAL3D+ convention, see :mod:`ispa_pose.geometry`).
        parts : bool
            Also compute the part-label image (needs part labels on the object).
        size : int, optional
            Render this one frame ``size``×``size`` (same camera, so the same picture at
            another resolution; the next frame is at :attr:`size` again).  Only where
            :attr:`resizable`; costs a framebuffer reallocation each way.
        """
        pyrender = self._pyrender
        flags = pyrender.RenderFlags.SKIP_CULL_FACES
        other = size is not None and int(size) != self.size
        if other and not self.resizable:
            raise ValueError("this platform cannot render at another size")
        with self._lock:
            if self._closed:
                raise RuntimeError("renderer is closed")
            self._scene.set_pose(self._camera, camera_pose(vp))
            if other:
                self._renderer.viewport_width = self._renderer.viewport_height = int(size)  # type: ignore[arg-type]
            try:
                rgb, depth = self._renderer.render(self._scene, flags=flags)
            finally:
                if other:
                    self._renderer.viewport_width = self._renderer.viewport_height = self.size
        depth = np.asarray(depth, dtype=np.float32)
        alpha = (depth > 0).astype(np.float32)
        # With MSAA (synthetic photos) colour is multisampled but the resolved depth is
        # one sample: thin parts can tint background pixels that alpha calls empty.
        # Keep colour and alpha consistent.
        rgb = np.where(alpha[..., None] > 0, rgb[..., :3], self._background).astype(np.uint8)
        out = RenderResult(rgb=rgb, alpha=alpha, depth=depth)
        if parts:
            out.parts = self._part_image(depth, vp)
        return out

    def _part_image(self, depth: np.ndarray, vp: Viewpoint) -> np.ndarray:
        obj = self._object
        if obj.face_parts is None or obj.face_centroids is None:
            raise ValueError("this object has no part labels")
        if obj.tree is None:
            from scipy.spatial import cKDTree

            obj.tree = cKDTree(obj.face_centroids)
        points, mask = backproject(depth, vp, self.yfov_deg)
        labels = np.zeros(depth.shape, dtype=np.uint8)
        if len(points):
            _, idx = obj.tree.query(points)
            labels[mask] = obj.face_parts[idx]
        return labels

    def close(self) -> None:
        """Free this renderer's OpenGL context; other renderers keep working."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._renderer.delete()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def __enter__(self) -> TemplateRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
