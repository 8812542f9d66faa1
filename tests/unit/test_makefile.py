"""The Makefile's help lists every target, and make eval writes no tracked file by default."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _make(*args: str) -> str:
    if shutil.which("make") is None:
        pytest.skip("no make")
    out = subprocess.run(["make", "-s", "-C", str(ROOT), *args], capture_output=True,
                         text=True, timeout=60, check=True)  # fmt: skip
    return re.sub(r"\x1b\[[0-9;]*m", "", out.stdout)


def test_make_help_lists_every_target() -> None:
    text = (ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([a-zA-Z0-9][a-zA-Z0-9_-]*):(?!=)", text, re.M))
    listed = {line.split()[0] for line in _make("help").splitlines() if line.strip()}
    assert targets and targets <= listed, sorted(targets - listed)


def test_make_eval_writes_build_unless_asked_for_the_model_card() -> None:
    plain = _make("-n", "eval")
    assert "build/evaluation.json" in plain and "models/" not in plain.split("ispa-eval", 1)[1]
    card = _make("-n", "eval", "MODEL_CARD=1")
    assert "--model-card models/README.md" in card
