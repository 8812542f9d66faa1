"""LoopSettings: the one home of the loop's defaults, read from a model set's manifest."""

from __future__ import annotations

import json
import shutil
from dataclasses import fields
from pathlib import Path

import pytest

from ispa_pose.aligner import AlignOptions
from ispa_pose.loop_settings import InvalidLoopSettings, LoopSettings
from ispa_pose.model_set import ModelSet
from ispa_pose.networks import ModelSetError

MODELS = Path(__file__).resolve().parents[2] / "models"


def test_align_options_default_to_the_loop_settings_and_round_trip() -> None:
    d, o = LoopSettings(), AlignOptions()
    assert o.loop == d
    s = LoopSettings(max_iterations=3, tau_deg=(5.0, 4.0, 3.0), hypotheses=2, flip=True,
                     guard_deg=30.0, max_jump_deg=60.0, mirror_average=True)  # fmt: skip
    opts = AlignOptions.from_loop(s, mirror=True)
    assert opts.loop == s and opts.mirror and opts.tau == (5.0, 4.0, 3.0)


def test_overrides_keep_unset_fields_and_spread_a_scalar_tau() -> None:
    s = LoopSettings().with_overrides(max_iterations=None, tau_deg=3, hypotheses=4)
    assert s.tau_deg == (3.0, 3.0, 3.0) and s.hypotheses == 4
    assert s.max_iterations == LoopSettings().max_iterations
    with pytest.raises(TypeError, match="unknown"):
        LoopSettings().with_overrides(iterations=3)


@pytest.mark.parametrize(
    "bad",
    [{"max_iterations": 0}, {"max_iterations": 51}, {"hypotheses": 17}, {"max_jump_deg": 0.0},
     {"guard_deg": -1.0}, {"tau_deg": (1.0, float("nan"), 1.0)}, {"flip": 1}],
)  # fmt: skip
def test_out_of_range_settings_are_refused(bad: dict) -> None:
    with pytest.raises(InvalidLoopSettings):
        LoopSettings(**bad)


def test_manifest_block_round_trips_and_is_strict() -> None:
    s = LoopSettings(max_iterations=2, tau_deg=(3.0,) * 3, hypotheses=2)
    block = json.loads(json.dumps(s.to_manifest()))
    assert LoopSettings.from_manifest(block) == s
    assert set(block) == {f.name for f in fields(LoopSettings)}
    assert LoopSettings.from_manifest(None) == LoopSettings()
    assert LoopSettings.from_manifest({"hypotheses": 2}) == LoopSettings(hypotheses=2)
    for bad in ({"iterations": 3}, {"hypotheses": 0}, [1, 2]):
        with pytest.raises(InvalidLoopSettings):
            LoopSettings.from_manifest(bad)


def test_a_model_set_serves_its_manifests_loop_block(tmp_path: Path) -> None:
    shipped = ModelSet.load(MODELS, verify=False)
    assert shipped.loop == LoopSettings.from_manifest(shipped.manifest.raw.get("loop"))
    copy = tmp_path / "models"
    shutil.copytree(MODELS, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["loop"] = {"max_iterations": 7, "hypotheses": 3}
    (copy / "manifest.json").write_text(json.dumps(manifest))
    loop = ModelSet.load(copy, verify=False).loop
    assert (loop.max_iterations, loop.hypotheses) == (7, 3)
    manifest["loop"] = {"max_iterations": 70}
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelSetError, match="max_iterations"):
        ModelSet.load(copy, verify=False)
