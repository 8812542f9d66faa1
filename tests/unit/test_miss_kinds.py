"""tools/miss_kinds.py: each miss named by the transformation of the truth it is nearest to."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from ispa_pose.geometry import Viewpoint

_PATH = Path(__file__).resolve().parents[2] / "tools" / "miss_kinds.py"
_spec = importlib.util.spec_from_file_location("miss_kinds", _PATH)
assert _spec is not None and _spec.loader is not None
M = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(M)


@pytest.mark.parametrize(
    ("truth", "answer", "symmetry", "want"),
    [
        (60.0, 240.0, 1, "turn"),  # front and back swapped
        (60.0, -55.0, 1, "mirror"),  # the other side
        (60.0, 125.0, 1, "reflection"),  # the same side, turned away from the camera
        (-70.0, -110.0, 1, "reflection"),  # the real side-view chairs' miss
        (0.0, 95.0, 1, "other 60–120°"),  # a front view answered from the side
        (10.0, 60.0, 1, "other"),
        (60.0, -60.0, 2, "mirror"),  # a table: the reflection is the mirror modulo 180°
        (60.0, 120.0, 2, "mirror"),
        (0.0, 90.0, 2, "other 60–120°"),
    ],
)
def test_a_miss_is_named_by_the_nearest_transformation_of_the_truth(
    truth: float, answer: float, symmetry: int, want: str
) -> None:
    assert M.kind(Viewpoint(answer, 10, 0), Viewpoint(truth, 10, 0), symmetry) == want


def _record(category: str, truth: float, final: float) -> dict:
    return {"category": category, "truth": [truth, 15.0, 0.0], "final": [final, 15.0, 0.0]}


def test_only_misses_are_counted_per_category_and_pooled(tmp_path: Path) -> None:
    records = [
        _record("chair", 60, 62),  # right
        _record("chair", 60, 120),  # reflection
        _record("chair", 60, 240),  # turn
        _record("diningtable", 30, 205),  # right modulo 180°
        _record("diningtable", 30, -30),  # mirror
    ]
    c = M.count(records)
    assert c["chair"]["photos"] == 3 and c["chair"]["misses"] == 2
    assert c["chair"]["reflection"] == 1 and c["chair"]["turn"] == 1
    assert c["diningtable"]["misses"] == 1 and c["diningtable"]["mirror"] == 1
    assert c["all"]["photos"] == 5 and c["all"]["misses"] == 3
    path = tmp_path / "r.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    out = subprocess.run(
        [sys.executable, str(_PATH), str(path)], capture_output=True, text=True, check=True
    ).stdout
    assert out.splitlines()[-1] == "| all | 5 | 3 | 1 | 1 | 1 | 0 | 0 |"
    assert out.splitlines()[2].startswith("| chair | 3 | 2 |")
