"""Generate procedural training furniture with Infinigen, in our frame (run with bpy's Python).

Runs in its own virtual environment (``make generated`` creates ``.venv-infinigen`` from
Debian's ``/usr/bin/python3.11``: ``pip install bpy==4.2.0 infinigen==1.15.5``), because
Infinigen pins numpy 1.26 and Blender's module, neither of which the service uses::

    .venv-infinigen/bin/python tools/infinigen/generate.py OUT chair:ChairFactory:0-59 ...

Each spec is ``category:Factory:first-last`` (seeds inclusive); ``Factory`` is one of
Infinigen's (``FACTORY_MODULES``) or one of our variants of them (``VARIANTS``: a factory with
one of its draws forced, e.g. ``ShellChairFactory``). Per asset: a fresh scene,
the factory's ``spawn_asset(seed)`` under ``FixedSeed(seed)``, modifiers applied and all
mesh children joined, duplicate vertices welded and degenerate debris dropped, collapse-
decimated to at most ``--max-faces`` triangles, rotated from Infinigen's frame (+z up,
front +x) to ours (+z up, front −y; dining tables keep their long side along x, so a long
side faces the front), centred in x/y with its floor at z = 0, then checked and written
as ``OUT/<category>/<Factory>_<seed>.ply``.

Checks (a failed seed is recorded in ``OUT/<category>/rejected.json`` with its reason and never
retried; one file per category, so two processes may share ``OUT`` if they generate
different categories): extent below 4 m (broken seeds have legs kilometres long), height below 2.5 m,
every side above 0.2 m; seating and beds must have their top quarter (backrest,
headboard) behind the centre (+y), tables their long side along x.

Resumable: existing files and rejected seeds are skipped, so re-running the same command
continues where it stopped. ``bpy`` crashes at interpreter exit, hence ``os._exit``.
Beds: ``BedFactory`` runs two cloth simulations (~7 min an asset here), so ``make
generated`` asks it for fewer seeds; ``BedFrameFactory`` frames get a mattress of our own
(a rounded box on the frame, between the headboard and the foot).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import sys
import time
import traceback
from pathlib import Path

FACTORY_MODULES = {
    "ChairFactory": "infinigen.assets.objects.seating.chairs.chair",
    "OfficeChairFactory": "infinigen.assets.objects.seating.chairs.office_chair",
    "BarChairFactory": "infinigen.assets.objects.seating.chairs.bar_chair",
    "SofaFactory": "infinigen.assets.objects.seating.sofa",
    "ArmChairFactory": "infinigen.assets.objects.seating.sofa",
    "BedFactory": "infinigen.assets.objects.seating.bed",
    "BedFrameFactory": "infinigen.assets.objects.seating.bedframe",
    "TableDiningFactory": "infinigen.assets.objects.tables.dining_table",
}
# Variants: our name → (Infinigen's factory, the leg style forced on it). Infinigen 1.15.5's
# OfficeChairFactory draws its legs from ("single_stand", "wheeled") and leaves out its
# "straight" style (four legs with stretchers; its note: seat and legs may not touch, which
# does not show in a render): forced, it gives shell chairs on four legs, a kind of chair
# the other factories do not make (the café chairs among Sweet Home 3D's held-out chairs).
VARIANTS = {"ShellChairFactory": ("OfficeChairFactory", "straight")}
MAX_EXTENT_M = 4.0
MAX_HEIGHT_M = 2.5
MIN_SIDE_M = 0.2


def parse_spec(spec: str) -> tuple[str, str, list[int]]:
    """``chair:ChairFactory:0-59`` → ("chair", "ChairFactory", [0, …, 59])."""
    category, factory, seeds = spec.split(":")
    if factory not in FACTORY_MODULES and factory not in VARIANTS:
        known = sorted([*FACTORY_MODULES, *VARIANTS])
        raise SystemExit(f"unknown factory {factory!r}; known: {known}")
    lo, _, hi = seeds.partition("-")
    return category, factory, list(range(int(lo), int(hi or lo) + 1))


def check(category: str, verts) -> str | None:  # noqa: ANN001 - numpy array
    """Reason to reject an asset already in our frame, or None."""
    lo, hi = verts.min(0), verts.max(0)
    ext = hi - lo
    if ext.max() > MAX_EXTENT_M or ext[2] > MAX_HEIGHT_M or ext.min() < MIN_SIDE_M:
        return f"implausible extent {[round(float(e), 2) for e in ext]} m"
    if category == "diningtable":
        if ext[0] < 0.9 * ext[1]:
            return "table's long side not along x"
        return None
    top = verts[verts[:, 2] > lo[2] + 0.75 * ext[2]]
    if len(top) == 0 or float(top[:, 1].mean()) <= 0.05 * ext[1]:
        return "no backrest/headboard behind the centre: front/back not verifiable"
    return None


def main() -> None:
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("specs", nargs="+", help="category:Factory:first-last")
    ap.add_argument("--max-faces", type=int, default=16000)
    a = ap.parse_args(argv)
    a.out = a.out.resolve()  # Generator() changes directory (Infinigen's configs are relative)
    rejected: dict[str, dict[str, str]] = {}
    todo = []
    for spec in a.specs:
        category, factory, seeds = parse_spec(spec)
        (a.out / category).mkdir(parents=True, exist_ok=True)
        rp = a.out / category / "rejected.json"
        rejected.setdefault(category, json.loads(rp.read_text()) if rp.exists() else {})
        for seed in seeds:
            name = f"{factory}_{seed:04d}"
            if not (a.out / category / f"{name}.ply").exists() and name not in rejected[category]:
                todo.append((category, factory, seed, name))
    print(f"{len(todo)} assets to generate", flush=True)
    if todo:
        gen = Generator()
        for category, factory, seed, name in todo:
            t0 = time.time()
            try:
                reason = gen.make(
                    category, factory, seed, a.out / category / f"{name}.ply", a.max_faces
                )
            except Exception as exc:  # noqa: BLE001 - a broken seed must not stop the batch
                traceback.print_exc()
                reason = f"generation failed: {exc!r}"
            if reason:
                rejected[category][name] = reason
                (a.out / category / "rejected.json").write_text(
                    json.dumps(rejected[category], indent=1, sort_keys=True)
                )
                print(f"REJECTED {name}: {reason}", flush=True)
            else:
                print(f"DONE {category}/{name} {time.time() - t0:.1f}s", flush=True)
    sys.stdout.flush()
    os._exit(0)  # bpy segfaults at normal interpreter shutdown


class Generator:
    """Blender/Infinigen state for a batch (gin configured once)."""

    def __init__(self) -> None:
        import gin
        from infinigen.core import init

        os.chdir(Path(importlib.import_module("infinigen_examples").__file__).parent.parent)
        init.apply_gin_configs(
            ["infinigen_examples/configs_indoor", "infinigen_examples/configs_nature"],
            configs=[], overrides=[], skip_unknown=True,
        )  # fmt: skip
        init.configure_blender()
        self.gin = gin

    def make(
        self, category: str, factory: str, seed: int, path: Path, max_faces: int
    ) -> str | None:
        import bmesh
        import bpy
        import numpy as np
        from infinigen.core.util import blender as butil
        from infinigen.core.util.math import FixedSeed
        from mathutils import Matrix

        butil.clear_scene()
        base, leg_style = VARIANTS.get(factory, (factory, None))
        with self.gin.unlock_config():
            module = importlib.import_module(FACTORY_MODULES[base])
        with FixedSeed(seed), forced_leg_style(module, leg_style):
            fac = getattr(module, base)(seed)
            asset = fac.spawn_asset(seed)
            fac.finalize_assets(asset)
        obj = join_meshes(bpy, butil, asset)
        bm = bmesh.new()
        bm.from_mesh(obj.data)
        bmesh.ops.remove_doubles(bm, verts=bm.verts, dist=1e-6)
        bmesh.ops.dissolve_degenerate(bm, edges=bm.edges, dist=1e-6)
        bmesh.ops.delete(bm, geom=[v for v in bm.verts if not v.link_faces], context="VERTS")
        bm.to_mesh(obj.data)
        bm.free()
        obj.data.calc_loop_triangles()
        n = len(obj.data.loop_triangles)
        if n > max_faces:
            m = obj.modifiers.new("dec", "DECIMATE")
            m.decimate_type = "COLLAPSE"
            m.ratio = max_faces / n
            with butil.SelectObjects(obj):
                bpy.ops.object.modifier_apply(modifier=m.name)
        if category != "diningtable":  # front +x → front −y: (x, y, z) → (y, −x, z)
            obj.data.transform(Matrix.Rotation(-np.pi / 2, 4, "Z"))
        co = np.array([v.co for v in obj.data.vertices])
        if len(co) == 0:
            return "empty mesh"
        lo, hi = co.min(0), co.max(0)
        obj.data.transform(Matrix.Translation((-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2])))
        obj.data.update()
        co = np.array([v.co for v in obj.data.vertices])
        if factory == "BedFrameFactory":
            add_mattress(bpy, obj, co, seed)
            co = np.array([v.co for v in obj.data.vertices])
        reason = check(category, co)
        if reason:
            return reason
        path.parent.mkdir(parents=True, exist_ok=True)
        butil.select_none()
        obj.select_set(True)
        bpy.context.view_layer.objects.active = obj
        part = path.with_suffix(".part.ply")
        bpy.ops.wm.ply_export(
            filepath=str(part), export_selected_objects=True, apply_modifiers=True,
            export_normals=False, export_uv=False, export_colors="NONE",
            forward_axis="Y", up_axis="Z", export_triangulated_mesh=True,
        )  # fmt: skip
        part.rename(path)
        return None


@contextlib.contextmanager
def forced_leg_style(module, style: str | None):  # noqa: ANN001 - an Infinigen module
    """While active, the module's draw of a leg style (``choice`` over its styles) gives
    ``style``; every other draw is left alone. Fails if no leg style was drawn (a changed
    Infinigen would otherwise quietly make the factory's usual chairs)."""
    if style is None:
        yield
        return
    draw = module.choice
    forced = []

    def choice(options, *args, **kwargs):  # noqa: ANN001, ANN202 - numpy.random.choice's
        if isinstance(options, list) and options == ["single_stand", "wheeled"]:
            forced.append(style)
            return style
        return draw(options, *args, **kwargs)

    module.choice = choice
    try:
        yield
    finally:
        module.choice = draw
    if not forced:
        raise RuntimeError(f"{module.__name__} drew no leg style to force to {style!r}")


def join_meshes(bpy, butil, root):  # noqa: ANN001, ANN201 - Blender objects
    """Apply modifiers on root and its mesh descendants, bake transforms, join into one."""
    meshes = []
    for o in [root, *root.children_recursive]:
        if o.type != "MESH":
            continue
        bpy.context.view_layer.objects.active = o
        for m in list(o.modifiers):
            try:
                with butil.SelectObjects(o):
                    bpy.ops.object.modifier_apply(modifier=m.name)
            except RuntimeError as exc:
                print(f"  modifier {o.name}/{m.name}: {exc}", file=sys.stderr)
        meshes.append(o)
    if not meshes:
        raise RuntimeError("asset has no mesh")
    for o in meshes:
        mw = o.matrix_world.copy()
        o.parent = None
        o.matrix_world = mw
    with butil.SelectObjects(meshes):
        bpy.ops.object.transform_apply(location=True, rotation=True, scale=True)
    if len(meshes) > 1:
        with butil.SelectObjects(meshes, active=0):
            bpy.ops.object.join()
    obj = meshes[0]
    for o in list(bpy.data.objects):
        if o is not obj:
            bpy.data.objects.remove(o, do_unlink=True)
    return obj


def add_mattress(bpy, frame, co, seed: int) -> None:  # noqa: ANN001 - Blender objects, numpy array
    """A bevelled box mattress on a bed frame (our frame: headboard at +y, floor z = 0).

    The frame's rails are taken as the highest level in the middle of the bed that is
    not the headboard: the mattress lies on it, 18–25 cm thick, inset 2 cm from the sides.
    """
    import numpy as np

    lo, hi = co.min(0), co.max(0)
    ext = hi - lo
    mid = co[(np.abs(co[:, 1]) < 0.3 * ext[1]) & (np.abs(co[:, 0]) < 0.45 * ext[0])]
    rail = float(np.percentile(mid[:, 2], 90)) if len(mid) else 0.35 * ext[2]
    rail = min(max(rail, 0.15), 0.6)
    thick = float(np.random.default_rng(seed).uniform(0.18, 0.25))
    w, d = ext[0] - 0.04, ext[1] * 0.92 - 0.04
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    m = bpy.context.active_object
    m.scale = (w, d, thick)
    m.location = (0.0, -ext[1] * 0.04, rail + thick / 2)
    bpy.ops.object.transform_apply(location=True, rotation=True, scale=True)
    bev = m.modifiers.new("bevel", "BEVEL")
    bev.width = 0.04
    bev.segments = 3
    bpy.ops.object.modifier_apply(modifier=bev.name)
    bpy.ops.object.transform_apply(location=True, rotation=True, scale=True)
    frame.select_set(True)
    m.select_set(True)
    bpy.context.view_layer.objects.active = frame
    bpy.ops.object.join()


if __name__ == "__main__":
    main()
