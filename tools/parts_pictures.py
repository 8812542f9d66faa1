"""Before/after pictures of part transfer on a large photo the project may ship.

A held-out Sweet Home 3D chair rendered at 2000² over one of Debian's MATE background
photos (the project's own render; no validation photo), aligned with the shipped models,
its parts transferred with GrabCut in the networks' crop (before) and with the object
mask of ``ispa_pose.part_transfer`` (after), both drawn with ``ispa_client.overlay``
beside the alignment overlay. ``docs/applications.md``'s pictures are made with::

    python tools/parts_pictures.py docs/parts-before.jpg docs/parts-after.jpg docs/overlay-large.jpg
"""

from __future__ import annotations

import argparse
import io
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from ispa_client.overlay import render_overlay, render_parts_overlay, save_picture  # noqa: E402
from ispa_client.types import AlignmentResult, AlignmentStep, StepTimings, Timings, ViewpointDelta  # noqa: E402
from ispa_client.types import Viewpoint as ClientViewpoint  # noqa: E402
from ispa_pose.aligner import AlignOptions  # noqa: E402
from ispa_pose.geometry import Viewpoint  # noqa: E402
from ispa_pose.meshes import to_scene  # noqa: E402
from ispa_pose.model_set import ModelSet  # noqa: E402
from ispa_pose.part_transfer import DEFAULT_SETTINGS, transfer_parts  # noqa: E402
from ispa_pose.preprocess import mask_box  # noqa: E402
from ispa_pose.rendering import TemplateRenderer  # noqa: E402
from ispa_pose.templates import TemplateRegistry  # noqa: E402
from ispa_train.importer import read_index  # noqa: E402

SIDE = 2000


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("overlay", type=Path)
    ap.add_argument("--index", type=Path, default=Path("data/sweethome3d/index.json"))
    ap.add_argument(
        "--background", type=Path, default=Path("/usr/share/backgrounds/mate/nature/Blinds.jpg")
    )
    ap.add_argument("--mesh", type=int, default=4, help="which held-out chair")
    a = ap.parse_args()
    chairs = [e for e in read_index(a.index) if e.split == "test" and e.category == "chair"]
    e = chairs[a.mesh % len(chairs)]
    scene = to_scene(trimesh.load(str(a.index.parent / e.path), process=False))
    vp = Viewpoint(35.0, 18.0, 0.0, 2.4)
    with TemplateRenderer(scene, SIDE) as r:
        res = r.render(vp)
    bg = np.asarray(Image.open(a.background).convert("RGB").resize((SIDE, SIDE)))
    alpha = res.alpha[..., None]
    photo = (res.rgb * alpha + bg * (1 - alpha)).astype(np.uint8)
    box = mask_box(res.alpha)
    assert box is not None
    models = ModelSet.load("models", threads=1)
    aligner = models.aligner()
    template = TemplateRegistry.load("templates").for_category("chair")
    with models.template_renderer(template, 192) as tr:
        pf = aligner.photo_features(photo, box)
        result = aligner.align_features(tr, pf, AlignOptions.from_loop(models.loop))
        names = template.part_names
        before = transfer_parts(aligner, tr, photo, pf, result.viewpoint, len(names),
                                replace(DEFAULT_SETTINGS, silhouette="grabcut"))  # fmt: skip
        after = transfer_parts(aligner, tr, photo, pf, result.viewpoint, len(names))
        sil = aligner.silhouette(tr, result.viewpoint, pf)
    save_picture(render_parts_overlay(photo, before.labels, names), a.before)
    save_picture(render_parts_overlay(photo, after.labels, names), a.after)
    buf = io.BytesIO()
    Image.fromarray(((sil > 0) * 255).astype(np.uint8), "L").save(buf, format="PNG")
    v = result.viewpoint
    steps = tuple(
        AlignmentStep(
            index=st.index,
            rendered=ClientViewpoint(*st.rendered.angles(), 2.2),
            delta=ViewpointDelta(*(float(d) for d in st.delta)),
            updated=ClientViewpoint(*st.updated.angles(), 2.2),
            timings=StepTimings(0, 0, 0),
        )  # fmt: skip
        for st in result.trajectory
    )
    client = AlignmentResult(
        viewpoint=ClientViewpoint(v.azimuth, v.elevation, v.tilt, 2.2), trajectory=steps,
        converged=result.converged, iterations=result.iterations,
        coarse=ClientViewpoint(*result.coarse.angles(), 2.2), score=result.score,
        timings=Timings(0, 0, 0, 0, 0, 0), silhouette_png=buf.getvalue(),
    )  # fmt: skip
    save_picture(render_overlay(photo, client, (box.x0, box.y0, box.x1, box.y1)), a.overlay)
    truth = res.alpha > 0.5
    for name, out in (("before", before), ("after", after)):
        on = out.labels > 0
        iou = (on & truth).sum() / max((on | truth).sum(), 1)
        print(
            f"{name}: labelled pixels on the chair {100 * (on & truth).sum() / max(on.sum(), 1):.0f} %, mask IoU {iou:.2f}"
        )  # noqa: T201


if __name__ == "__main__":
    main()
