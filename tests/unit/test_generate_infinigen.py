"""tools/infinigen/generate.py's pure parts (the generation itself needs bpy's venv)."""

from __future__ import annotations

import importlib.util
import types
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[2] / "tools" / "infinigen" / "generate.py"
_spec = importlib.util.spec_from_file_location("infinigen_generate", _PATH)
assert _spec is not None and _spec.loader is not None
G = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(G)


def test_specs_name_category_factory_and_inclusive_seed_ranges() -> None:
    assert G.parse_spec("chair:ChairFactory:3-5") == ("chair", "ChairFactory", [3, 4, 5])
    assert G.parse_spec("bed:BedFrameFactory:7") == ("bed", "BedFrameFactory", [7])
    with pytest.raises(SystemExit, match="unknown factory"):
        G.parse_spec("chair:LampFactory:0-1")


def _chair(back_y: float = 0.2, scale: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(0)
    seat = rng.uniform([-0.25, -0.25, 0.0], [0.25, 0.25, 0.45], (200, 3))
    back = rng.uniform([-0.25, back_y - 0.03, 0.45], [0.25, back_y + 0.03, 0.9], (100, 3))
    return np.vstack([seat, back]) * scale


def test_checks_accept_a_chair_with_its_back_behind_and_reject_broken_ones() -> None:
    assert G.check("chair", _chair()) is None
    assert "backrest" in G.check("chair", _chair(back_y=-0.2))  # back in front: flipped
    assert "extent" in G.check("chair", _chair(scale=6.0))  # legs kilometres long, etc.
    table = np.random.default_rng(1).uniform([-0.8, -0.45, 0.0], [0.8, 0.45, 0.75], (300, 3))
    assert G.check("diningtable", table) is None
    assert "long side" in G.check("diningtable", table[:, [1, 0, 2]])


def test_a_variant_forces_its_leg_style_and_leaves_other_draws_alone() -> None:
    draws: list[object] = []

    def choice(options, *args, **kwargs):  # noqa: ANN001, ANN202 - numpy's signature
        draws.append(options)
        return options[0]

    module = types.SimpleNamespace(__name__="fake_office_chair", choice=choice)
    assert G.VARIANTS["ShellChairFactory"] == ("OfficeChairFactory", "straight")
    assert G.parse_spec("chair:ShellChairFactory:0-1")[1] == "ShellChairFactory"
    with G.forced_leg_style(module, "straight"):
        assert module.choice(["single_stand", "wheeled"]) == "straight"
        assert module.choice([4, 32]) == 4  # the polygon count is still drawn
    assert module.choice is choice  # restored
    assert draws == [[4, 32]]


def test_a_forced_leg_style_that_is_never_drawn_is_an_error() -> None:
    module = types.SimpleNamespace(__name__="changed_factory", choice=lambda o: o[0])
    with pytest.raises(RuntimeError, match="drew no leg style"):
        with G.forced_leg_style(module, "straight"):
            module.choice(["a", "b"])
    with G.forced_leg_style(module, None):  # no variant: nothing forced, nothing checked
        module.choice(["a", "b"])
