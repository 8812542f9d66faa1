"""Import 3D furniture into the canonical frame and write a dataset index.

Sources:

* ``ispa-import sweethome3d`` obtains Debian's ``sweethome3d-furniture`` package
  (``apt-get download``), extracts its ``.sh3f`` catalogs, maps catalog entries to our
  categories, applies each entry's ``modelRotation`` and catalog size, converts from
  Sweet Home 3D's frame (y up, front +z) to ours (+z up, front −y) and writes GLB files
  plus ``index.json``.  The split (template / train / test) is fixed by the committed
  ``sweethome3d_split.json`` so held-out instances never leak into training.
* ``ispa-import sweethome3d --library nonfree --out data/sweethome3d-nonfree`` does the
  same for Debian's ``sweethome3d-furniture-nonfree`` (users' contributions under the Free
  Art License 1.3, in Debian's non-free area, which it fetches with a private apt
  configuration when the machine's sources lack that area): train and test instances
  by ``sweethome3d_nonfree_split.json``, no templates.
* ``ispa-import folder DIR --category chair --up z --front=-y`` converts any folder of
  OBJ/PLY/GLB/OFF meshes (users' own CAD models) the same way.
* ``ispa-import generated DIR`` imports procedurally generated training meshes laid out as
  ``DIR/<category>/*.ply`` (what ``ispa_train.generate`` writes: +z up, front −y) as
  *training* instances; they never enter the held-out split.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import subprocess
import zipfile
from collections import Counter
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from ispa_pose.meshes import frame_rotation, load_canonical, normalize_scene, to_scene

log = logging.getLogger(__name__)

PACKAGE = "sweethome3d-furniture"
SPLIT_FILE = "sweethome3d_split.json"
SH3D_UP, SH3D_FRONT = "y", "+z"


@dataclass(frozen=True)
class Library:
    """A Debian package of Sweet Home 3D catalogs and the committed split of its entries."""

    package: str
    split_file: str
    area: str  # Debian archive area the package is in


LIBRARIES = {
    "free": Library(PACKAGE, SPLIT_FILE, "main"),
    "nonfree": Library(
        "sweethome3d-furniture-nonfree", "sweethome3d_nonfree_split.json", "non-free"
    ),
}
# Where apt-get download looks when the machine's own sources lack the package's area.
DEBIAN_MIRROR = "http://deb.debian.org/debian"
DEBIAN_SUITE = "bookworm"
DEBIAN_KEYRING = Path("/usr/share/keyrings/debian-archive-keyring.gpg")


@dataclass(frozen=True)
class CatalogEntry:
    """One piece of furniture in a Sweet Home 3D catalog."""

    catalog: str
    model: str  # path of the OBJ inside the .sh3f zip, without the leading slash
    name: str
    width: float
    depth: float
    height: float
    model_rotation: tuple[float, ...] | None

    @property
    def key(self) -> str:
        """Stable id, e.g. ``Scopia/chair3``."""
        return f"{self.catalog}/{Path(self.model).stem}"


@dataclass(frozen=True)
class IndexEntry:
    """A mesh in the dataset index, already in the canonical frame."""

    id: str
    category: str
    split: str  # "template", "train" or "test"
    path: str  # relative to the index file
    source: str
    licence: str


LICENCES = {
    "BlendSwap-CC-0": "CC0-1.0",
    "BlendSwap-CC-BY": "CC-BY-3.0 (Blend Swap contributors)",
    "KatorLegaz": "CC-BY-3.0-US (Andrew Kator & Jennifer Legaz)",
    "Reallusion": "CC-BY-3.0-US (Reallusion)",
    "Scopia": "CC-BY-3.0 (Scopia Visual Interfaces Systems)",
    "Contributions": "Free-Art-1.3 (Sweet Home 3D contributors, named in debian/copyright)",
    "LucaPresidente": "Free-Art-1.3 (LucaPresidente)",
}


def parse_catalog(name: str, text: str) -> list[CatalogEntry]:
    """Parse a ``PluginFurnitureCatalog.properties`` file into entries."""
    fields: dict[int, dict[str, str]] = {}
    for line in text.splitlines():
        if not line or line.startswith("#") or "=" not in line:
            continue
        k, v = line.split("=", 1)
        m = re.match(r"(\w+)#(\d+)$", k.strip())
        if m:
            fields.setdefault(int(m.group(2)), {})[m.group(1)] = v.strip()
    out = []
    for _, f in sorted(fields.items()):
        if "model" not in f or not f["model"].lower().endswith(".obj"):
            continue
        rot = tuple(float(x) for x in f["modelRotation"].split()) if "modelRotation" in f else None
        out.append(
            CatalogEntry(
                catalog=name,
                model=f["model"].lstrip("/"),
                name=f.get("name", ""),
                width=float(f.get("width", 0) or 0),
                depth=float(f.get("depth", 0) or 0),
                height=float(f.get("height", 0) or 0),
                model_rotation=rot,
            )
        )
    return out


def obtain_package(cache: Path, library: Library = LIBRARIES["free"]) -> Path:
    """Download and extract ``library``'s Debian package into ``cache``; return its furniture folder."""
    # The free package keeps the folder it always had, so existing caches stay valid.
    base = cache if library.package == PACKAGE else cache / library.package
    furniture = base / "extracted" / "usr/share/sweethome3d/furniture"
    if furniture.is_dir() and any(furniture.glob("*.sh3f")):
        return furniture
    base.mkdir(parents=True, exist_ok=True)
    debs = sorted(base.glob(f"{library.package}_*.deb"))
    if not debs:
        download_package(library, base)
        debs = sorted(base.glob(f"{library.package}_*.deb"))
    subprocess.run(["dpkg-deb", "-x", str(debs[-1]), str(base / "extracted")], check=True)
    return furniture


def download_package(library: Library, dest: Path) -> None:
    """``apt-get download`` the package into ``dest``.

    A package outside Debian's main area (``non-free``) is usually not in the machine's
    sources. Then apt fetches it through a private configuration under ``dest/apt``:
    Debian's mirror and suite with that area, its own package lists, and the machine's
    Debian archive keyring, so the download is verified as usual and the system's apt
    setup is left alone.
    """
    if subprocess.run(["apt-get", "download", library.package], cwd=dest).returncode == 0:
        return
    if library.area == "main" or not DEBIAN_KEYRING.is_file():
        raise RuntimeError(f"apt-get download {library.package} failed")
    conf = dest.resolve() / "apt"
    (conf / "sources.list.d").mkdir(parents=True, exist_ok=True)
    (conf / "lists" / "partial").mkdir(parents=True, exist_ok=True)
    (conf / "archives" / "partial").mkdir(parents=True, exist_ok=True)
    (conf / "sources.list.d" / "debian.sources").write_text(
        f"Types: deb\nURIs: {DEBIAN_MIRROR}\nSuites: {DEBIAN_SUITE}\n"
        f"Components: {library.area}\nSigned-By: {DEBIAN_KEYRING}\n"
    )
    opts = [
        "-o", "Dir::Etc::SourceList=/dev/null",
        "-o", f"Dir::Etc::SourceParts={conf / 'sources.list.d'}",
        "-o", f"Dir::State::Lists={conf / 'lists'}",
        "-o", f"Dir::Cache={conf}",
        "-o", "Dir::Cache::pkgcache=", "-o", "Dir::Cache::srcpkgcache=",
    ]  # fmt: skip
    log.info(
        "fetching %s from %s %s/%s", library.package, DEBIAN_MIRROR, DEBIAN_SUITE, library.area
    )
    subprocess.run(["apt-get", *opts, "update", "-qq"], check=True)
    subprocess.run(["apt-get", *opts, "download", library.package], cwd=dest, check=True)


def sh3d_rotation(entry: CatalogEntry) -> np.ndarray:
    """The catalog's modelRotation (row-major 3×3), or identity."""
    if entry.model_rotation is None:
        return np.eye(3)
    return np.asarray(entry.model_rotation, dtype=np.float64).reshape(3, 3)


def fix_black_textured_materials(scene: trimesh.Scene) -> trimesh.Scene:
    """Textured materials with an all-zero diffuse colour show their texture, as in Sweet Home 3D.

    Some Blender MTLs say ``Kd 0 0 0`` next to ``map_Kd``; glTF would multiply the
    texture by that black base colour.
    """
    for g in scene.geometry.values():
        mat = getattr(g.visual, "material", None)
        if isinstance(mat, trimesh.visual.material.SimpleMaterial) and mat.image is not None:
            if np.all(np.asarray(mat.diffuse)[:3] == 0):
                mat.diffuse = np.array([255, 255, 255, np.asarray(mat.diffuse)[3]], dtype=np.uint8)
        elif (
            isinstance(mat, trimesh.visual.material.PBRMaterial)
            and mat.baseColorTexture is not None
        ):
            f = mat.baseColorFactor
            if f is not None and np.all(np.asarray(f)[:3] == 0):
                mat.baseColorFactor = np.array([255, 255, 255, np.asarray(f)[3]], dtype=np.uint8)
    return scene


def convert_entry(entry: CatalogEntry, root: Path) -> trimesh.Scene:
    """Load one catalog OBJ and bring it to the canonical frame.

    Sweet Home 3D first applies ``modelRotation`` to the model, then stretches its
    bounding box to the catalog's width (x), height (y) and depth (z); we do the
    same before converting frames so the proportions match the catalog.
    """
    scene = fix_black_textured_materials(
        to_scene(trimesh.load(str(root / entry.model), process=False))
    )
    t = np.eye(4)
    t[:3, :3] = sh3d_rotation(entry)
    for g in scene.geometry.values():
        g.apply_transform(t)
    lo, hi = scene.bounds
    size = np.maximum(hi - lo, 1e-9)
    target = np.array([entry.width, entry.height, entry.depth])
    if np.all(target > 0):
        s = np.eye(4)
        s[:3, :3] = np.diag(target / size)
        for g in scene.geometry.values():
            g.apply_transform(s)
    return normalize_scene(scene, frame_rotation(SH3D_UP, SH3D_FRONT))


def load_split(library: Library = LIBRARIES["free"]) -> dict[str, dict[str, str]]:
    """The committed split: catalog key → {"category", "split"[, "shape"]}.

    ``shape`` names the entry whose shape it repeats (a colour variant); both are always
    in the same split.
    """
    text = resources.files("ispa_train").joinpath(library.split_file).read_text()
    return json.loads(text)["entries"]


def import_sweethome3d(
    out: Path, cache: Path, library: Library = LIBRARIES["free"]
) -> list[IndexEntry]:
    """Run the Sweet Home 3D import of ``library``; write GLBs and ``index.json`` under ``out``."""
    furniture = obtain_package(cache, library)
    split = load_split(library)
    todo: list[tuple[CatalogEntry, Path]] = []
    for sh3f in sorted(furniture.glob("*.sh3f")):
        root = cache / "catalogs" / sh3f.stem
        with zipfile.ZipFile(sh3f) as z:
            if not root.is_dir():
                z.extractall(root)
            text = z.read("PluginFurnitureCatalog.properties").decode("latin-1")
        for e in parse_catalog(sh3f.stem, text):
            if e.key in split:
                todo.append((e, root))
    twice = sorted(k for k, n in Counter(e.key for e, _ in todo).items() if n > 1)
    if twice:
        raise RuntimeError(f"catalog keys in the split that name two entries: {twice}")
    missing = set(split) - {e.key for e, _ in todo}
    if missing:
        raise RuntimeError(
            f"catalog entries in the split but not in the package: {sorted(missing)}"
        )
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    index = []
    for e, root in tqdm(todo, desc="import", unit="mesh"):
        info = split[e.key]
        rel = f"meshes/{e.key.replace('/', '__')}.glb"
        if not (out / rel).exists():
            scene = convert_entry(e, root)
            (out / rel).write_bytes(scene.export(file_type="glb"))
        index.append(
            IndexEntry(
                id=e.key,
                category=info["category"],
                split=info["split"],
                path=rel,
                source=f"Debian {library.package}: {e.catalog}/{e.model} ({e.name})",
                licence=LICENCES.get(e.catalog, "see debian/copyright"),
            )
        )
    write_index(out, index, {"source": library.package, "frame": "+z up, front -y, unit diagonal"})
    return index


def import_folder(src: Path, out: Path, category: str, up: str, front: str) -> list[IndexEntry]:
    """Convert every mesh in ``src`` into the canonical frame as held-out test instances."""
    exts = {".obj", ".ply", ".glb", ".gltf", ".off", ".stl"}
    files = sorted(p for p in src.rglob("*") if p.suffix.lower() in exts)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    index = []
    seen: set[str] = set()
    for p in tqdm(files, desc="import", unit="mesh"):
        # The id keeps the relative path and extension, so a/chair.obj, b/chair.obj and
        # chair.ply stay apart.
        mid = p.relative_to(src).as_posix().replace("/", "__")
        if mid in seen:
            raise ValueError(f"duplicate mesh id {mid!r}")
        seen.add(mid)
        scene = load_canonical(p, up=up, front=front)
        rel = f"meshes/{mid}.glb"
        (out / rel).write_bytes(scene.export(file_type="glb"))
        index.append(IndexEntry(mid, category, "test", rel, str(p), "user supplied"))
    write_index(out, index, {"source": str(src), "frame": "+z up, front -y, unit diagonal"})
    return index


GENERATED_LICENCE = "procedural output of Infinigen (BSD-3-Clause, Princeton University)"


def import_generated(src: Path, out: Path) -> list[IndexEntry]:
    """Convert ``src/<category>/*.{ply,obj,glb}`` (front −y, +z up) into training instances.

    Skips meshes already converted, so re-running after more were generated only adds
    the new ones.
    """
    exts = {".obj", ".ply", ".glb"}
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    index = []
    files = sorted(p for p in src.glob("*/*") if p.suffix.lower() in exts)
    for p in tqdm(files, desc="import", unit="mesh"):
        category = p.parent.name
        mid = f"generated/{category}/{p.stem}"
        rel = f"meshes/{category}__{p.stem}.glb"
        if not (out / rel).exists():
            try:
                scene = load_canonical(p, up="z", front="-y")
            except ValueError as exc:
                log.warning("skipping %s: %s", p, exc)
                continue
            (out / rel).write_bytes(scene.export(file_type="glb"))
        index.append(
            IndexEntry(mid, category, "train", rel, f"{p.parent.name}/{p.name}", GENERATED_LICENCE)
        )
    if not index:
        raise FileNotFoundError(f"no meshes under {src}/<category>/")
    write_index(out, index, {"source": str(src), "frame": "+z up, front -y, unit diagonal"})
    return index


def write_index(out: Path, entries: list[IndexEntry], meta: dict[str, str]) -> None:
    """Write ``index.json`` (entries plus metadata) under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    doc = {**meta, "entries": [asdict(e) for e in entries]}
    (out / "index.json").write_text(json.dumps(doc, indent=1))


def read_index(path: Path) -> list[IndexEntry]:
    """Read an ``index.json``; paths stay relative to its folder."""
    doc = json.loads(Path(path).read_text())
    return [IndexEntry(**e) for e in doc["entries"]]


def main(argv: list[str] | None = None) -> None:
    """CLI entry point of ``ispa-import``."""
    ap = argparse.ArgumentParser(prog="ispa-import", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("sweethome3d", help="import Debian's sweethome3d-furniture")
    a.add_argument(
        "--library",
        choices=sorted(LIBRARIES),
        default="free",
        help="free: sweethome3d-furniture (templates, train, test); nonfree: "
        "sweethome3d-furniture-nonfree (train, test)",
    )
    a.add_argument("--out", type=Path, default=Path("data/sweethome3d"))
    a.add_argument("--cache", type=Path, default=Path("data/cache"))
    b = sub.add_parser("folder", help="import a folder of OBJ/PLY/GLB/OFF meshes")
    b.add_argument("src", type=Path)
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--category", required=True)
    b.add_argument("--up", default="z")
    b.add_argument("--front", default="-y")
    g = sub.add_parser("generated", help="import generated training meshes (DIR/<category>/*.ply)")
    g.add_argument("src", type=Path)
    g.add_argument("--out", type=Path, default=Path("data/generated"))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.cmd == "sweethome3d":
        idx = import_sweethome3d(args.out, args.cache, LIBRARIES[args.library])
    elif args.cmd == "generated":
        idx = import_generated(args.src, args.out)
    else:
        idx = import_folder(args.src, args.out, args.category, args.up, args.front)
    counts: dict[str, int] = {}
    for e in idx:
        counts[f"{e.category}/{e.split}"] = counts.get(f"{e.category}/{e.split}", 0) + 1
    log.info("wrote %s: %s", args.out / "index.json", json.dumps(counts, sort_keys=True))


if __name__ == "__main__":
    main()
