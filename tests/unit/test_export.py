"""ONNX export of untrained heads: files, manifest, parity, dynamic batch, and NetworkSet.

One export for the module (about 2 s); tests that damage a model set work on a copy.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("torch")
import torch  # noqa: E402

pytest.importorskip("onnxruntime")
import onnxruntime as ort  # noqa: E402

from ispa_pose.geometry import AZIMUTH_BINS  # noqa: E402
from ispa_pose.networks import NETWORK_NAMES, Manifest, ModelSetError, NetworkSet, sha256  # noqa: E402
from ispa_pose.rendering import TEMPLATE_MULTISAMPLE  # noqa: E402
from ispa_train import onnx_export as E  # noqa: E402

ALL = ("correspondence", "coarse", "disparity", "pose", "direct")
# The legacy (TorchScript) exporter that onnx_export uses warns on every export.
pytestmark = [
    pytest.mark.filterwarnings("ignore:Constant folding:UserWarning"),
    pytest.mark.filterwarnings("ignore:You are using the legacy TorchScript:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:The feature will be removed:DeprecationWarning"),
]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    manifest = E.export(None, out)
    return out, manifest


@pytest.fixture
def copy(exported: tuple[Path, dict[str, Any]], tmp_path: Path) -> Path:
    dst = tmp_path / "models"
    shutil.copytree(exported[0], dst)
    return dst


def entries(manifest: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {**manifest["networks"], **manifest["baselines"]}


def test_export_writes_five_networks_and_a_manifest(
    exported: tuple[Path, dict[str, Any]],
) -> None:
    out, manifest = exported
    assert sorted(p.name for p in out.glob("*.onnx")) == sorted(f"{n}.onnx" for n in ALL)
    assert json.loads((out / "manifest.json").read_text()) == manifest
    assert set(manifest["networks"]) == set(NETWORK_NAMES)
    assert set(manifest["baselines"]) == {"direct"}
    assert manifest["training"] == {"trained": False}
    assert manifest["template_ids"] == []
    assert manifest["template_render"] == {"multisample": TEMPLATE_MULTISAMPLE}
    assert manifest["bins"]["azimuth"]["n"] == AZIMUTH_BINS.n
    for name, e in entries(manifest).items():
        assert e["file"] == f"{name}.onnx"
        assert e["sha256"] == sha256(out / e["file"])
        assert 0 <= e["parity_max_abs_diff"] < E.PARITY_TOLERANCE
        assert all(shape[0] == "batch" for shape in e["inputs"].values())


@pytest.mark.parametrize("name", ALL)
def test_every_network_takes_any_batch(exported: tuple[Path, dict[str, Any]], name: str) -> None:
    out, manifest = exported
    e = entries(manifest)[name]
    sess = ort.InferenceSession(str(out / e["file"]), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == list(e["inputs"])
    assert [o.name for o in sess.get_outputs()] == e["outputs"]
    shapes = {k: tuple(v[1:]) for k, v in e["inputs"].items()}
    for batch in (1, 5):
        outs = sess.run(None, E.random_inputs(shapes, batch, seed=batch))
        assert len(outs) == len(e["outputs"])
        for o in outs:
            assert o.shape[0] == batch and np.isfinite(o).all()


def test_network_set_loads_the_export_and_runs_it(exported: tuple[Path, dict[str, Any]]) -> None:
    out, _ = exported
    nets = NetworkSet(out, threads=1)
    assert nets.manifest.input_size == 160
    assert nets.manifest.template_ids == []
    res = nets.run("coarse", {"features": np.zeros((2, 112, 10, 10), np.float32)})
    assert res["azimuth"].shape == (2, 16) and res["elevation"].shape == (2, 7)
    # The manifest's baseline comes along, for AlignOptions.direct_start.
    assert nets.names == {*NETWORK_NAMES, "direct"}
    d = nets.run("direct", {"features": np.zeros((1, 112, 10, 10), np.float32)})
    assert d["azimuth"].shape == (1, 360) and d["tilt"].shape == (1, 60)


def test_a_network_set_without_baselines_still_loads(copy: Path) -> None:
    m = json.loads((copy / "manifest.json").read_text())
    del m["baselines"]
    (copy / "manifest.json").write_text(json.dumps(m))
    (copy / "direct.onnx").unlink()
    assert NetworkSet(copy, threads=1).names == set(NETWORK_NAMES)


@pytest.mark.parametrize("name", NETWORK_NAMES)
def test_network_set_refuses_a_changed_byte(copy: Path, name: str) -> None:
    path = copy / f"{name}.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(ModelSetError, match="sha256"):
        NetworkSet(copy, threads=1)
    # Without verification the same (still parseable) file is accepted.
    if name == "disparity":
        NetworkSet(copy, threads=1, verify=False)


def test_network_set_refuses_a_missing_file(copy: Path) -> None:
    (copy / "pose.onnx").unlink()
    with pytest.raises(ModelSetError, match="missing"):
        NetworkSet(copy, threads=1)


def test_network_set_refuses_a_missing_manifest_or_network(copy: Path) -> None:
    manifest = json.loads((copy / "manifest.json").read_text())
    del manifest["networks"]["disparity"]
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelSetError, match="disparity"):
        NetworkSet(copy, threads=1)
    (copy / "manifest.json").unlink()
    with pytest.raises(ModelSetError, match="manifest"):
        NetworkSet(copy, threads=1)


def test_export_of_a_checkpoint_carries_its_weights_and_metadata(tmp_path: Path) -> None:
    from ispa_train.train import Heads

    torch.manual_seed(3)
    heads = Heads().eval()
    history = [{"step": 4, "val_daz_med": 9.0}, {"step": 8, "val_daz_med": 7.5}]
    ckpt = tmp_path / "checkpoint.pt"
    torch.save(
        {
            "heads": heads.state_dict(),
            "step": 8,
            "config": {"steps": 8, "seed": 0, "history": history},
            "template_ids": ["chair-chair", "sofa-sofa2"],
        },
        ckpt,
    )
    out = tmp_path / "models"
    manifest = E.export(ckpt, out, extra={"note": "test"})
    assert manifest["template_ids"] == ["chair-chair", "sofa-sofa2"]
    # A checkpoint that does not say how its template grid was rendered predates the
    # field: pyrender's 4x MSAA.
    assert manifest["template_render"] == {"multisample": 4}
    assert manifest["note"] == "test"
    t = manifest["training"]
    assert t["trained"] is True and t["step"] == 8
    assert t["config"] == {"steps": 8, "seed": 0}  # the history is not copied whole
    assert t["final_validation"] == history[-1:]
    # The exported coarse classifier is the checkpoint's, not a fresh one.
    feats = E.random_inputs({"features": (112, 10, 10)}, 2, seed=9)["features"]
    with torch.no_grad():
        want = heads.coarse(torch.from_numpy(feats))[0].numpy()
    got = NetworkSet(out, threads=1).run("coarse", {"features": feats})["azimuth"]
    assert np.abs(got - want).max() < 1e-4


def test_export_of_a_tuned_trunk_serves_the_tuned_block(tmp_path: Path) -> None:
    from ispa_train import networks as N
    from ispa_train.train import Heads

    torch.manual_seed(4)
    heads = Heads(tune_trunk=True)
    with torch.no_grad():
        for p in heads.trunk_top.parameters():  # type: ignore[union-attr]
            p.mul_(1 + 0.1 * torch.randn_like(p))  # a change of the size training makes
    ckpt = tmp_path / "checkpoint.pt"
    torch.save({"heads": heads.state_dict(), "step": 1, "config": {"tune_trunk": True}}, ckpt)
    manifest = E.export(ckpt, tmp_path / "models")
    assert "fine-tuned" in manifest["backbone"]
    image = E.random_inputs({"image": (3, 160, 160)}, 1, seed=5)["image"]
    got = NetworkSet(tmp_path / "models", threads=1).run("correspondence", {"image": image})
    heads.eval()
    x = torch.from_numpy(image)
    with torch.no_grad():
        want = N.Trunk(pretrained=True, top=heads.trunk_top).eval()(x).numpy()
        frozen = N.Trunk(pretrained=True).eval()(x).numpy()
    assert np.abs(got["features"] - want).max() < 1e-3
    assert np.abs(got["features"] - frozen).max() > 1e-2


def test_checkpoint_records_how_its_templates_were_rendered(tmp_path: Path) -> None:
    from ispa_train.train import Heads

    ckpt = tmp_path / "checkpoint.pt"
    torch.save(
        {"heads": Heads().state_dict(), "step": 1, "config": {}, "template_multisample": 0},
        ckpt,
    )
    manifest = E.export(ckpt, tmp_path / "models")
    assert manifest["template_render"] == {"multisample": 0}
    assert NetworkSet(tmp_path / "models", threads=1).manifest.template_multisample == 0


def test_manifest_without_template_render_means_4x_msaa() -> None:
    assert Manifest({}).template_multisample == 4
    assert Manifest({"template_render": {"multisample": 0}}).template_multisample == 0
