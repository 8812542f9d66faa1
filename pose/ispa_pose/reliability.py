"""How far to trust an answer: the estimated probability that it is right.

The pose head's ``score`` ranks the hypotheses of one photo; it says little about
whether the answer is right across photos.  A model set may carry a small logistic
model, ``reliability.json`` beside its manifest, that turns three signals the service
already computes into the probability that the answer is within ``criterion_deg`` of
the truth (geodesic, modulo the template's symmetry about +z, as ``ispa-eval`` counts a
photo right):

``score_logit``
    log(s / (1 − s)) of the returned hypothesis' score s;
``direct_support``
    the direct classifier's probability that the azimuth is within 15° of the answer's;
``coarse_support``
    CNN_G's probability of the azimuth sectors whose centre is within one sector width
    (22.5°) of the answer's.

Both supports are taken modulo the template's symmetry. Two classifiers on the photo's
trunk features that do not back the loop's answer are the sign that it walked away
(or that the photo is unlike anything the networks know).

The model is fitted by ``python -m ispa_lab.reliability fit`` on ``ispa-eval`` records of
shapes the networks never saw (``make reliability``); the server answers it as
``AlignResponse.reliability`` and leaves the field unset for a model set without the
file (or without a direct classifier).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ispa_pose.geometry import Viewpoint

RELIABILITY_FILE = "reliability.json"
"""The model's file name in a model folder."""
FEATURES = ("score_logit", "direct_support", "coarse_support")
"""The signals, in the order of the model's weights."""
DIRECT_WINDOW_DEG = 15.0
"""``direct_support`` counts the direct classifier's 1° classes this close to the answer."""
COARSE_WINDOW_DEG = 22.5
"""``coarse_support`` counts CNN_G's sectors whose centre is this close (one sector width)."""
SCORE_EPS = 1e-4
"""Scores are clipped to [ε, 1 − ε] before the logit."""
Probabilities = Sequence[float] | np.ndarray
"""A classifier's probabilities over equal azimuth classes from −180°."""


def support(p: Probabilities, azimuth: float, symmetry: int, window_deg: float) -> float:
    """The probability mass of ``p`` — over n equal azimuth classes from −180°, class i
    centred at −180° + (i + ½)·360°/n — whose centre is within ``window_deg`` of
    ``azimuth`` (modulo the template's ``symmetry``; 0, continuous: all of it)."""
    q = np.asarray(p, np.float64)
    if symmetry == 0:
        return float(q.sum())
    centres = -180.0 + (np.arange(len(q)) + 0.5) * (360.0 / len(q))
    period = 360.0 / max(1, int(symmetry))
    d = (centres - azimuth) % period
    return float(q[np.minimum(d, period - d) <= window_deg + 1e-9].sum())


def signals(
    viewpoint: Viewpoint,
    score: float,
    direct_p: Probabilities,
    coarse_p: Probabilities,
    symmetry: int,
) -> list[float]:
    """The model's inputs (:data:`FEATURES`) for one answer.

    Parameters
    ----------
    viewpoint : Viewpoint
        The answer.
    score : float
        The pose head's score of the answer, in [0, 1].
    direct_p, coarse_p : sequence of float
        The direct classifier's azimuth probabilities (360 1° classes from −180°) and
        CNN_G's (its sectors from −180°), for the same photo.
    symmetry : int
        The template's rotational symmetry about +z (1 none, 2 for 180°, 0 continuous).
    """
    s = min(max(float(score), SCORE_EPS), 1.0 - SCORE_EPS)
    az = viewpoint.azimuth
    return [
        math.log(s / (1.0 - s)),
        support(direct_p, az, symmetry, DIRECT_WINDOW_DEG),
        support(coarse_p, az, symmetry, COARSE_WINDOW_DEG),
    ]


@dataclass(frozen=True)
class Reliability:
    """A fitted reliability model.

    Attributes
    ----------
    weights : tuple of float
        One per :data:`FEATURES`.
    bias : float
    criterion_deg : float
        What "right" means: within this many degrees of the truth.
    networks : dict of str to str
        The sha256 of every network of the model set it was fitted for (the manifest's):
        another set's answers are right and wrong on other photos, so a model fitted for
        one set says nothing about another (:meth:`check`).
    fitted_on : str
        What the model was fitted on (the records, their count and accuracy), for people.
    """

    weights: tuple[float, ...]
    bias: float
    criterion_deg: float
    networks: dict[str, str]
    fitted_on: str = ""

    def probability(self, x: list[float]) -> float:
        """P(right | signals ``x``)."""
        z = self.bias + sum(w * v for w, v in zip(self.weights, x, strict=True))
        return 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))

    def __call__(
        self,
        viewpoint: Viewpoint,
        score: float,
        direct_p: Probabilities,
        coarse_p: Probabilities,
        symmetry: int,
    ) -> float:
        """P(``viewpoint`` is right), from its score and the two classifiers (:func:`signals`)."""
        return self.probability(signals(viewpoint, score, direct_p, coarse_p, symmetry))

    def to_json(self) -> dict[str, Any]:
        """The file's content."""
        return {
            "features": list(FEATURES),
            "weights": [float(w) for w in self.weights],
            "bias": float(self.bias),
            "criterion_deg": float(self.criterion_deg),
            "networks": dict(sorted(self.networks.items())),
            "fitted_on": self.fitted_on,
        }

    @classmethod
    def from_json(cls, raw: Any, source: str = RELIABILITY_FILE) -> Reliability:
        """Parse and check a file's content; ValueError names what is wrong."""
        if not isinstance(raw, dict):
            raise ValueError(f"{source}: expected a JSON object")
        if raw.get("features") != list(FEATURES):
            raise ValueError(
                f"{source}: features must be {list(FEATURES)}, got {raw.get('features')!r}"
            )
        try:
            weights = tuple(float(w) for w in raw["weights"])
            bias = float(raw["bias"])
            criterion = float(raw["criterion_deg"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(
                f"{source}: needs numeric weights, bias and criterion_deg ({e})"
            ) from e
        if len(weights) != len(FEATURES):
            raise ValueError(f"{source}: {len(FEATURES)} weights expected, got {len(weights)}")
        if not all(math.isfinite(v) for v in (*weights, bias)) or not 0 < criterion <= 180:
            raise ValueError(
                f"{source}: weights and bias must be finite, criterion_deg in (0, 180]"
            )
        networks = raw.get("networks")
        if not isinstance(networks, dict) or not networks:
            raise ValueError(f"{source}: needs the networks it was fitted for (name: sha256)")
        nets = {str(k): str(v) for k, v in networks.items()}
        return cls(weights, bias, criterion, nets, str(raw.get("fitted_on", "")))

    def check(self, networks: dict[str, str], source: str = RELIABILITY_FILE) -> None:
        """Refuse (ValueError) a model fitted for other networks than ``networks``
        (name: sha256, as the manifest lists them)."""
        if self.networks != networks:
            differ = sorted(n for n in {*self.networks, *networks}
                            if self.networks.get(n) != networks.get(n))  # fmt: skip
            raise ValueError(
                f"{source} was fitted for other networks ({', '.join(differ)} differ): "
                "refit it for these (make reliability) or remove it"
            )

    @classmethod
    def load(cls, root: str | Path) -> Reliability | None:
        """The model of the model folder ``root``; None when it has none."""
        path = Path(root) / RELIABILITY_FILE
        if not path.exists():
            return None
        try:
            raw = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not JSON ({e})") from e
        return cls.from_json(raw, str(path))

    def save(self, root: str | Path) -> Path:
        """Write the model into the model folder ``root``."""
        path = Path(root) / RELIABILITY_FILE
        path.write_text(json.dumps(self.to_json(), indent=1) + "\n")
        return path


def discard_stale(root: str | Path, networks: dict[str, str]) -> bool:
    """Remove ``root``'s reliability.json when it was fitted for other ``networks`` (an
    export that replaced them); True when one was removed.  A malformed file is removed too:
    nothing could load it."""
    path = Path(root) / RELIABILITY_FILE
    if not path.exists():
        return False
    try:
        model = Reliability.load(root)
        if model is not None and model.networks == networks:
            return False
    except ValueError:
        pass
    path.unlink()
    return True
