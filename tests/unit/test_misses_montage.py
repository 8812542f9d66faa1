"""tools/misses_montage.py: the most-missed instances' first pictures, stacked."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

_PATH = Path(__file__).resolve().parents[2] / "tools" / "misses_montage.py"
_spec = importlib.util.spec_from_file_location("misses_montage", _PATH)
assert _spec is not None and _spec.loader is not None
M = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(M)


def _picture(path: Path, height: int, width: int, value: int) -> None:
    Image.fromarray(np.full((height, width, 3), value, np.uint8)).save(path)


def test_the_most_missed_instances_come_first_one_picture_each(tmp_path: Path) -> None:
    _picture(tmp_path / "chair-003-Scopia_stool.png", 10, 30, 50)
    _picture(tmp_path / "chair-001-Blend_cafe.png", 12, 20, 100)
    _picture(tmp_path / "chair-009-Blend_cafe.png", 12, 20, 150)  # the café chair: 2 misses
    _picture(tmp_path / "notes.png", 5, 5, 0)  # not a miss picture: ignored
    one = np.asarray(M.montage(tmp_path, rows=1))
    assert one.shape == (12, 20, 3) and (one == 100).all()  # its first picture, by name
    both = np.asarray(M.montage(tmp_path, rows=5))
    assert both.shape == (22, 30, 3)
    assert (both[:12, :20] == 100).all() and (both[:12, 20:] == 255).all()  # padded white
    assert (both[12:, :] == 50).all()


def test_an_empty_folder_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="no miss pictures"):
        M.montage(tmp_path, rows=3)
