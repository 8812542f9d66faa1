"""``ispa-eval --photos``: real-photo evaluation on photos the test makes.

The photos are renders of the committed chair and sofa templates over a flat
background (what the networks should find easily) with labels.json entries written by
the test: the correct label, a label turned by 180° (must be a miss, with a picture),
an explicit box, and ignored ``_`` keys.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import MODELS, TEMPLATES

from ispa_lab.evaluate import main, model_card_table, read_labelled_photos
from ispa_lab.reliability import symmetries
from ispa_pose.geometry import Viewpoint, geodesic_error_deg
from ispa_pose.reliability import Reliability
from ispa_pose.rendering import RendererUnavailable, TemplateRenderer
from ispa_pose.templates import TemplateRegistry

ROOT = Path(__file__).resolve().parents[2]


def _render(category: str, vp: Viewpoint, size: int = 320) -> np.ndarray:
    template = TemplateRegistry.load(TEMPLATES).for_category(category)
    try:
        r = TemplateRenderer(template, size)
    except RendererUnavailable as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    try:
        res = r.render(Viewpoint(vp.azimuth, vp.elevation, vp.tilt, 2.6))
    finally:
        r.close()
    a = res.alpha[..., None]
    return (res.rgb * a + np.array([200, 190, 170]) * (1 - a)).astype(np.uint8)


@pytest.fixture(scope="module")
def photo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("photos")
    chair = _render("chair", Viewpoint(35.0, 15.0, 0.0))
    sofa = _render("sofa", Viewpoint(-40.0, 20.0, 0.0))
    wide = np.full((320, 480, 3), (200, 190, 170), np.uint8)
    wide[:, 100:420] = chair
    for name, img in (("chair.png", chair), ("sofa.jpg", sofa), ("wide.png", wide)):
        cv2.imwrite(str(d / name), img[..., ::-1])
    labels = {
        "_note": "ignored",
        "chair.png": {"category": "chair", "azimuth": 35, "elevation": 15, "tilt": 0},
        "sofa.jpg": {"category": "sofa", "azimuth": 140, "elevation": 20},  # truth −40: a flip
        "wide.png": {
            "category": "chair",
            "azimuth": 35,
            "elevation": 15,
            "box": [100, 0, 420, 320],
        },
    }
    (d / "labels.json").write_text(json.dumps(labels))
    return d


def test_photos_report_counts_errors_and_pictures_the_misses(
    photo_dir: Path, tmp_path: Path
) -> None:
    """The report counts every labelled photo, its figures are those of the records, and
    exactly the photos more than 30° off are pictured (the sofa's label is its photo
    turned by 180°, so it is one of them whatever the networks answer near the truth)."""
    out, rec = tmp_path / "real.json", tmp_path / "real.jsonl"
    misses = tmp_path / "misses"
    main(["--photos", str(photo_dir), "--models", str(MODELS), "--templates", str(TEMPLATES),
          "--json", str(out), "--records", str(rec), "--misses", str(misses),
          "--threads", "1"])  # fmt: skip
    rep = json.loads(out.read_text())
    assert rep["chair"]["count"] == 2 and rep["sofa"]["count"] == 1
    assert rep["pooled"]["count"] == 3
    assert rep["config"]["source"] == str(photo_dir)
    records = {r["mesh"]: r for r in map(json.loads, rec.read_text().splitlines())}
    errors = {
        name: geodesic_error_deg(Viewpoint(*r["final"]), Viewpoint(*r["truth"]))
        for name, r in records.items()
    }
    chairs = [errors["chair.png"], errors["wide.png"]]
    assert rep["chair"]["final"]["acc_pi_6"] == sum(e <= 30 for e in chairs) / 2
    assert rep["sofa"]["final"]["med_err_deg"] == pytest.approx(errors["sofa.jpg"], abs=0.01)
    assert errors["sofa.jpg"] > 90.0  # its label is the photo turned by 180°
    pictured = sorted(p.name for p in misses.iterdir())
    assert pictured == sorted(n.rsplit(".", 1)[0] + ".png" for n, e in errors.items() if e > 30)
    strip = cv2.imread(str(misses / "sofa.png"))
    assert strip is not None and strip.shape[1] > strip.shape[0]
    # Each answer's reliability is the shipped model's on the record's own signals, and
    # the report sums them up against what was right.
    model = Reliability.load(MODELS)
    assert model is not None
    sym = symmetries(TEMPLATES)
    for r in records.values():
        want = model(
            Viewpoint(*r["final"]),
            max(r["scores"]),
            r["direct_azimuth_p"],
            r["coarse_azimuth_p"],
            sym[r["category"]],
        )
        assert r["reliability"] == pytest.approx(want, abs=1e-4)
    rel = rep["pooled"]["reliability"]
    assert rel["count"] == 3
    assert rel["mean_reliability"] == pytest.approx(
        np.mean([r["reliability"] for r in records.values()]), abs=1e-3
    )
    assert rel["accuracy"] == pytest.approx(np.mean([e <= 30 for e in errors.values()]), abs=1e-3)
    assert "Reliability (`AlignResponse.reliability`) over these 3 answers" in model_card_table(rep)


def test_start_at_truth_starts_every_photo_at_its_label(photo_dir: Path, tmp_path: Path) -> None:
    """``--start-at-truth`` (the loop's fixed point): the start is the label, even where
    CNN_G would start elsewhere (the sofa's label is its photo turned by 180°)."""

    def starts(*extra: str) -> dict[str, dict]:
        rec = tmp_path / "r.jsonl"
        main(["--photos", str(photo_dir), "--models", str(MODELS), "--templates", str(TEMPLATES),
              "--records", str(rec), "--hypotheses", "1", "--max-iterations", "1",
              "--threads", "1", *extra])  # fmt: skip
        return {r["mesh"]: r for r in map(json.loads, rec.read_text().splitlines())}

    plain, at_truth = starts(), starts("--start-at-truth")
    for r in at_truth.values():
        assert r["start"] == r["truth"]
    sofa = plain["sofa.jpg"]
    assert geodesic_error_deg(Viewpoint(*sofa["start"]), Viewpoint(*sofa["truth"])) > 90
    assert sofa["start"] == sofa["coarse"]  # the default start is CNN_G's


def test_mirror_aligns_the_mirrored_photo_too_and_answers_in_the_photos_frame(
    photo_dir: Path, tmp_path: Path
) -> None:
    """``--mirror``: every photo is refined twice; the first hypothesis is the photo's own
    alignment, the second the alignment of its mirror image (what aligning a mirrored copy
    of the file answers), mirrored back into the photo's frame."""

    def records(folder: Path, *extra: str) -> dict[str, dict]:
        rec = tmp_path / f"{folder.name}{len(extra)}.jsonl"
        main(["--photos", str(folder), "--models", str(MODELS), "--templates", str(TEMPLATES),
              "--records", str(rec), "--json", str(tmp_path / "m.json"), "--hypotheses", "1",
              "--threads", "1", *extra])  # fmt: skip
        return {r["mesh"]: r for r in map(json.loads, rec.read_text().splitlines())}

    flipped = tmp_path / "flipped"
    flipped.mkdir()
    img = cv2.imread(str(photo_dir / "chair.png"))
    cv2.imwrite(str(flipped / "chair.png"), img[:, ::-1])
    (flipped / "labels.json").write_text(
        json.dumps({"chair.png": {"category": "chair", "azimuth": -35, "elevation": 15}})
    )
    both = records(photo_dir, "--mirror")["chair.png"]
    assert json.loads((tmp_path / "m.json").read_text())["config"]["mirror"] is True
    own = records(photo_dir)["chair.png"]
    of_mirror = records(flipped)["chair.png"]
    assert len(both["hypotheses"]) == 2  # the photo's and the mirror's
    photo_h, mirror_h = (Viewpoint(*h) for h in both["hypotheses"])
    assert geodesic_error_deg(photo_h, Viewpoint(*own["final"])) < 0.5
    # The mirrored crop is the mirrored photo's crop to a pixel, so the two runs agree to a
    # few degrees; not mirrored back, it would be the flipped photo's own answer.
    seen = Viewpoint(*of_mirror["final"])
    assert geodesic_error_deg(mirror_h, seen.mirrored()) < 5
    assert geodesic_error_deg(mirror_h, seen) > 20
    assert both["final"] in both["hypotheses"]


def test_scorer_probe_scores_the_labelled_view_against_its_turns(photo_dir: Path) -> None:
    """tools/scorer_probe.py scores the labelled view and its turns in order (0°, 90°,
    180°, 270°): CNN_R prefers a template render's labelled view to its 180° turn, and for
    the sofa, whose label is its photo turned by 180°, the turn to the label."""
    spec = importlib.util.spec_from_file_location("scorer_probe", ROOT / "tools/scorer_probe.py")
    assert spec is not None and spec.loader is not None
    probe = importlib.util.module_from_spec(spec)
    sys.modules["scorer_probe"] = probe  # dataclasses look their module up
    spec.loader.exec_module(probe)
    scores = probe.main(["--photos", str(photo_dir), "--models", str(MODELS),
                         "--templates", str(TEMPLATES), "--hypotheses", "1",
                         "--max-iterations", "1", "--threads", "1"])  # fmt: skip
    assert len(scores["chair"]) == 2 and len(scores["sofa"]) == 1
    for photo in scores["chair"]:
        assert set(photo) == set(probe.SCORERS) and len(photo["cnn_r"]) == 4
        assert photo["cnn_r"][0] > photo["cnn_r"][2]
    sofa = scores["sofa"][0]["cnn_r"]
    assert sofa[2] > sofa[0]


def test_labels_are_validated(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((32, 32, 3), np.uint8))
    (tmp_path / "labels.json").write_text(
        json.dumps({"a.png": {"category": "chair", "azimuth": 3}})
    )
    with pytest.raises(ValueError, match="elevation"):
        read_labelled_photos(tmp_path)
    lab = {"a.png": {"category": "chair", "azimuth": 3, "elevation": 4, "box": [5, 5, 2, 9]}}
    (tmp_path / "labels.json").write_text(json.dumps(lab))
    with pytest.raises(ValueError, match="box"):
        read_labelled_photos(tmp_path)
    (tmp_path / "labels.json").write_text(
        json.dumps({"b.png": {"category": "chair", "azimuth": 3, "elevation": 4}})
    )
    with pytest.raises(ValueError, match="b.png"):
        read_labelled_photos(tmp_path)
    with pytest.raises(SystemExit):  # the CLI turns a bad label into a usage error
        main(["--photos", str(tmp_path)])
    (tmp_path / "labels.json").write_text(json.dumps({"_only": "a note"}))
    with pytest.raises(ValueError, match="no labelled photos"):
        read_labelled_photos(tmp_path)


def test_categories_filter_and_tilt_default(photo_dir: Path) -> None:
    got = read_labelled_photos(photo_dir, ["sofa"])
    assert [p.name for p in got] == ["sofa.jpg"]
    assert got[0].truth == Viewpoint(140.0, 20.0, 0.0) and got[0].box is None
    assert got[0].image.shape == (320, 320, 3)


def test_meshes_eval_pictures_its_misses_and_writes_records(tmp_path: Path) -> None:
    """``ispa-eval --meshes`` on the chair template read with the wrong front (+y): every
    photo's truth is then the network's answer turned by ~180°, i.e. a miss to picture."""
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "chair.glb").write_bytes((TEMPLATES / "chair-chair" / "mesh.glb").read_bytes())
    bgs = tmp_path / "bg"
    bgs.mkdir()
    for i, colour in enumerate(((200, 190, 170), (90, 110, 130))):
        cv2.imwrite(str(bgs / f"bg{i}.png"), np.full((200, 260, 3), colour, np.uint8))
    out, rec, misses = tmp_path / "e.json", tmp_path / "e.jsonl", tmp_path / "misses"
    try:
        main(["--models", str(MODELS), "--templates", str(TEMPLATES), "--meshes", str(meshes),
              "--category", "chair", "--up", "z", "--front=y", "--backgrounds", str(bgs),
              "--count", "3", "--max-iterations", "2", "--hypotheses", "1", "--threads", "1",
              "--json", str(out), "--records", str(rec), "--misses", str(misses)])  # fmt: skip
    except RendererUnavailable as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    records = [json.loads(line) for line in rec.read_text().splitlines()]
    assert len(records) == 3 and {r["mesh"] for r in records} == {"chair.glb"}
    missed = [r for r in records if r["symmetric_error_deg"] > 30]
    assert len(missed) >= 2  # turned by 180°: at most a lucky one is not a miss
    pictures = sorted(p.name for p in misses.iterdir())
    assert len(pictures) == len(missed)
    assert all(p.startswith("chair-") and p.endswith("-chair.glb.png") for p in pictures)
    strip = cv2.imread(str(misses / pictures[0]))
    assert strip is not None and strip.shape[0] == 240
    rep = json.loads(out.read_text())
    assert rep["chair"]["by_mesh"]["chair.glb"]["count"] == 3
    assert rep["pooled"]["symmetric"]["final"]["acc_pi_6"] == pytest.approx(
        1 - len(missed) / 3, abs=1e-3
    )
    # The chair template has a backrest: no symmetry of its own forgives the half-turn.
    assert {r["instance_symmetry"] for r in records} == {1}
    assert (
        rep["chair"]["instance_symmetric"]["gross_error_rate"]
        == rep["chair"]["symmetric"]["gross_error_rate"]
    )


def test_appearance_symmetry_sees_what_a_photo_can_tell_apart() -> None:
    import trimesh

    from ispa_lab.evaluate import appearance_symmetry

    def painted(mesh: trimesh.Trimesh, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=[*rgb, 255])
        return mesh

    def box(extents: tuple[float, ...], at: tuple[float, ...] = (0.0, 0.0, 0.0)) -> trimesh.Trimesh:
        return trimesh.creation.box(
            extents, transform=trimesh.transformations.translation_matrix(at)
        )

    grey = (150, 150, 150)
    shapes = {
        "square": (trimesh.Scene([painted(box((1.0, 1.0, 0.5)), grey)]), 4),
        "slab": (trimesh.Scene([painted(box((1.6, 0.8, 0.5)), grey)]), 2),
        # Geometrically the slab, but one half is red: a photo tells the ends apart.
        "two-tone slab": (
            trimesh.Scene([
                painted(box((0.8, 0.8, 0.5), (-0.4, 0.0, 0.0)), grey),
                painted(box((0.8, 0.8, 0.5), (0.4, 0.0, 0.0)), (200, 40, 40)),
            ]),
            1,
        ),
        "chair": (
            trimesh.Scene([
                painted(box((0.8, 0.8, 0.1)), grey),
                painted(box((0.8, 0.1, 0.8), (0.0, 0.4, 0.4)), grey),
            ]),
            1,
        ),
    }  # fmt: skip
    try:
        r = TemplateRenderer(shapes["square"][0], 128)
    except RendererUnavailable as exc:
        pytest.skip(f"no offscreen OpenGL: {exc}")
    try:
        for name, (scene, order) in shapes.items():
            r.set_object(scene)
            assert appearance_symmetry(r) == order, name
    finally:
        r.close()


def test_category_models_align_their_category_with_their_own_set(
    photo_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--category-models sofa=DIR``: the sofa photo is aligned by DIR's set, the chairs by
    ``--models``; the records say which. DIR is a copy of the shipped set, so the answers
    must equal a run without the option; a set of another input size is refused."""
    import shutil

    other = tmp_path / "sofa-models"
    shutil.copytree(MODELS, other)
    common = ["--photos", str(photo_dir), "--templates", str(TEMPLATES), "--models", str(MODELS),
              "--max-iterations", "2", "--hypotheses", "1", "--threads", "1"]  # fmt: skip
    runs = {}
    for name, extra in (("plain", []), ("split", ["--category-models", f"sofa={other}"])):
        rec = tmp_path / f"{name}.jsonl"
        try:
            main([*common, "--records", str(rec), *extra])
        except RendererUnavailable as exc:
            pytest.skip(f"no offscreen OpenGL: {exc}")
        runs[name] = [json.loads(line) for line in rec.read_text().splitlines()]
    by_cat = {r["category"]: r["models"] for r in runs["split"]}
    assert by_cat == {"chair": str(MODELS), "sofa": str(other)}
    assert {r["models"] for r in runs["plain"]} == {str(MODELS)}
    assert [r["final"] for r in runs["split"]] == [r["final"] for r in runs["plain"]]

    manifest = json.loads((other / "manifest.json").read_text())
    manifest["input_size"] = 224
    (other / "manifest.json").write_text(json.dumps(manifest))
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main([*common, "--category-models", f"sofa={other}"])
    assert "another input_size than --models (224 against 160)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*common, "--category-models", f"stool={MODELS}"])
    assert "no template of category 'stool'" in capsys.readouterr().err


def test_loop_sweep_replays_a_larger_run_to_the_answers_of_smaller_runs(
    photo_dir: Path, tmp_path: Path
) -> None:
    """``ispa_lab.loop_sweep`` replays one ``--all-steps`` run (4 iterations, τ 1°, k 2)
    to the answers that real runs at fewer iterations, a larger τ and fewer hypotheses give."""
    from ispa_lab.loop_sweep import Point, read_records, replay

    def run(n: int, tau: float, k: int, *extra: str) -> dict[str, dict]:
        rec = tmp_path / f"n{n}t{tau:g}k{k}.jsonl"
        main(["--photos", str(photo_dir), "--models", str(MODELS), "--templates", str(TEMPLATES),
              "--records", str(rec), "--max-iterations", str(n), "--tau", str(tau),
              "--hypotheses", str(k), "--threads", "1", *extra])  # fmt: skip
        return (
            {r["mesh"]: r for r in read_records(rec)}
            if extra
            else {r["mesh"]: r for r in map(json.loads, rec.read_text().splitlines())}
        )

    big = run(4, 1.0, 2, "--all-steps")
    assert all(len(r["starts"]) == 2 and r["steps"] for r in big.values())
    for n, tau, k in ((1, 1.0, 1), (2, 5.0, 2), (4, 3.0, 1)):
        real = run(n, tau, k)
        for name, r in big.items():
            got = replay(r, Point(n, tau, k), run_tau=1.0).viewpoint
            assert geodesic_error_deg(got, Viewpoint(*real[name]["final"])) < 0.01, (
                name,
                n,
                tau,
                k,
            )
    with pytest.raises(ValueError, match="below the run"):
        replay(next(iter(big.values())), Point(2, 0.5, 1), run_tau=1.0)
    with pytest.raises(ValueError, match="not --all-steps|--all-steps"):
        read_records(tmp_path / "n1t1k1.jsonl")


def test_ispa_align_and_ispa_eval_without_loop_flags_give_the_same_answers(
    photo_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """What is measured is what is served: ``ispa align`` against a live server and
    ``ispa-eval`` with no loop flags run the model set's LoopSettings and answer alike."""
    from conftest import running_server, test_settings

    from ispa_client import cli

    rec = tmp_path / "served.jsonl"
    main(["--photos", str(photo_dir), "--models", str(MODELS), "--templates", str(TEMPLATES),
          "--records", str(rec), "--threads", "1"])  # fmt: skip
    measured = {r["mesh"]: r for r in map(json.loads, rec.read_text().splitlines())}
    labels = json.loads((photo_dir / "labels.json").read_text())
    capsys.readouterr()
    with running_server(test_settings(max_sessions=4)) as srv:
        for name, r in measured.items():
            box = labels[name].get("box")
            argv = ["align", str(photo_dir / name), "--category", labels[name]["category"],
                    "--json", "--server", srv.target]  # fmt: skip
            if box:
                argv += ["--box", ",".join(str(int(x)) for x in box)]
            assert cli.main(argv) == 0
            v = json.loads(capsys.readouterr().out)["viewpoint"]
            served = Viewpoint(v["azimuth"], v["elevation"], v["tilt"])
            assert geodesic_error_deg(served, Viewpoint(*r["final"])) < 0.5, (name, v, r["final"])


def test_parts_on_photos_with_masks_score_the_object_mask(photo_dir: Path, tmp_path: Path) -> None:
    """``ispa-eval --photos DIR --parts``: photos whose label names a mask PNG get their
    transferred parts scored as the object's mask, beside the box taken as the mask."""
    import shutil

    d = tmp_path / "masked"
    shutil.copytree(photo_dir, d)
    labels = json.loads((d / "labels.json").read_text())
    img = cv2.imread(str(d / "chair.png"))
    bg = np.all(img == (170, 190, 200), axis=-1)  # the flat background (BGR)
    cv2.imwrite(str(d / "chair-mask.png"), (~bg).astype(np.uint8) * 255)
    ys, xs = np.nonzero(~bg)
    labels["chair.png"]["mask"] = "chair-mask.png"
    labels["chair.png"]["box"] = [
        int(xs.min()),
        int(ys.min()),
        int(xs.max()) + 1,
        int(ys.max()) + 1,
    ]
    (d / "labels.json").write_text(json.dumps(labels))
    out = tmp_path / "parts.json"
    main(["--photos", str(d), "--models", str(MODELS), "--templates", str(TEMPLATES),
          "--json", str(out), "--parts", "--threads", "1"])  # fmt: skip
    rep = json.loads(out.read_text())["parts_foreground"]
    assert rep["count"] == 1 and rep["photos"][0]["photo"] == "chair.png"
    # The chair's legs and back leave most of its box empty: the box is a poor mask.
    assert rep["box_median_iou"] < 0.6
    assert rep["median_iou"] > 0.8 and rep["median_iou"] > rep["box_median_iou"] + 0.2
    bad = json.loads((d / "labels.json").read_text())
    cv2.imwrite(str(d / "small.png"), np.zeros((8, 8), np.uint8))
    bad["chair.png"]["mask"] = "small.png"
    (d / "labels.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="mask"):
        read_labelled_photos(d)
