"""ModelSet: the one owner of a model set's bins and template MSAA."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import pytest

from ispa_pose.geometry import AZIMUTH_BINS, ELEVATION_BINS, TILT_BINS, MuLawBins
from ispa_pose.model_set import ModelSet
from ispa_pose.networks import Manifest
from ispa_pose.templates import TemplateRegistry

REPO = Path(__file__).resolve().parents[2]

ODD_BINS = {
    "azimuth": {"n": 60, "mu": 15.0, "range_deg": 180.0},
    "elevation": {"n": 16, "mu": 8.0, "range_deg": 40.0},
    "tilt": {"n": 12, "mu": 5.0, "range_deg": 30.0},
}


def model_set(raw: dict) -> ModelSet:
    names = frozenset({"correspondence", "coarse", "disparity", "pose", "direct"})
    return ModelSet(SimpleNamespace(manifest=Manifest(raw), names=names))  # type: ignore[arg-type]


def test_the_aligner_decodes_with_the_manifest_bins() -> None:
    models = model_set({"bins": ODD_BINS})
    al = models.aligner()
    assert al.az_bins == MuLawBins(60, 15.0, 180.0, circular=True)
    assert al.el_bins == MuLawBins(16, 8.0, 40.0)
    assert al.tilt_bins == MuLawBins(12, 5.0, 30.0)
    assert al.runner is models.networks
    assert al.has_direct  # the set has the direct classifier, for direct_start
    runner = SimpleNamespace(run=None)
    assert models.aligner(runner).runner is runner  # type: ignore[arg-type]  # e.g. the batcher


def test_a_manifest_without_bins_gets_the_reference_bins() -> None:
    al = model_set({}).aligner()
    assert (al.az_bins, al.el_bins, al.tilt_bins) == (AZIMUTH_BINS, ELEVATION_BINS, TILT_BINS)


def test_shipped_models_agree_with_their_manifest() -> None:
    models = ModelSet.load(REPO / "models", threads=1, verify=False)
    assert models.bins == Manifest(models.manifest.raw).pose_bins
    assert models.aligner().az_bins.n == models.manifest.bins["azimuth"]["n"]


@pytest.mark.parametrize("samples", [0, 2])
def test_template_renderer_renders_as_the_manifest_says(samples: int) -> None:
    template = TemplateRegistry.load(REPO / "templates").for_category("chair")
    models = model_set({"template_render": {"multisample": samples}})
    with models.template_renderer(template, 32, warmup=False) as r:
        assert r.multisample == samples
    with models.template_renderer(template, 32, warmup=False, multisample=4) as r:
        assert r.multisample == 4  # an explicit experiment's override


def test_nothing_else_builds_an_aligner_or_reads_the_template_msaa() -> None:
    """Only ModelSet pairs networks with bins and templates with the manifest's MSAA."""
    offenders = []
    for folder in ("server", "lab", "export", "tools"):
        for path in (REPO / folder).rglob("*.py"):
            if path.name == "model_set.py":
                continue
            text = path.read_text()
            if re.search(r"\bAligner\(", text.replace("class Aligner(", "")):
                offenders.append(f"{path.relative_to(REPO)}: Aligner(")
            if "manifest.template_multisample" in text:
                offenders.append(f"{path.relative_to(REPO)}: manifest.template_multisample")
    assert not offenders
