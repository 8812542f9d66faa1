"""The loop's settings: the one home of its defaults.

:class:`LoopSettings` says how the render-and-compare loop runs when nobody chooses
otherwise: how many iterations, when to stop, how many starts, and the step rules. A
model set's ``manifest.json`` carries a ``loop`` block, the point it was measured best at
(``make sweep MODEL_CARD=1``, ``python -m ispa_lab.loop_sweep --write-manifest``), which
:meth:`LoopSettings.from_manifest` reads and :attr:`ispa_pose.model_set.ModelSet.loop`
serves. The field defaults below are the shipped set's measured point (model card,
"Choosing the loop's settings"): what a model set without a block, or a field missing
from one, falls back to. The server's ``ISPA_DEFAULT_*``
variables, ``ispa-eval``'s and the CLI's flags only override single fields.

A call's :class:`~ispa_pose.aligner.AlignOptions` is made from these
(:meth:`~ispa_pose.aligner.AlignOptions.from_loop`) plus what only that call knows (a
start, the experiment-only switches of the lab).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from ispa_pose.limits import MAX_HYPOTHESES, MAX_ITERATIONS_RANGE, MAX_TAU_DEG


class InvalidLoopSettings(ValueError):
    """A loop setting is out of range, or a manifest's ``loop`` block is malformed."""


@dataclass(frozen=True)
class LoopSettings:
    """How the loop runs by default.

    Attributes
    ----------
    max_iterations : int
        At most this many render-and-compare iterations per hypothesis.
    tau_deg : (3,) float
        Stop a hypothesis when its step moved azimuth, elevation and tilt by less than
        these (degrees).
    hypotheses : int
        Refine from CNN_G's top-k azimuths and answer the best scored.
    flip : bool
        Also refine every start turned by 180° in azimuth (twice the work).
    guard_deg : float
        The consensus guard (:attr:`~ispa_pose.aligner.AlignOptions.guard_deg`); 0: off.
    max_jump_deg : float
        After a hypothesis' first step, a step turning the azimuth by more than this ends
        the hypothesis where it stands; 180: off.
    mirror_average : bool
        CNN_R's left/right self-ensemble in every step (~1.4× the latency).
    """

    max_iterations: int = 3
    tau_deg: tuple[float, float, float] = (5.0, 5.0, 5.0)
    hypotheses: int = 2
    flip: bool = False
    guard_deg: float = 0.0
    max_jump_deg: float = 45.0
    mirror_average: bool = False

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise InvalidLoopSettings("; ".join(problems))

    def problems(self) -> list[str]:
        """Why these settings are out of range (empty when valid)."""
        out = []
        lo, hi = MAX_ITERATIONS_RANGE
        if not (_is_int(self.max_iterations) and lo <= self.max_iterations <= hi):
            out.append(f"max_iterations must be in {lo}..{hi}")
        tau = self.tau_deg
        if not (
            isinstance(tau, tuple)
            and len(tau) == 3
            and all(_is_real(t) and 0.0 <= t <= MAX_TAU_DEG for t in tau)
        ):
            out.append(f"tau must be three finite angles in 0..{MAX_TAU_DEG:g} degrees")
        if not (_is_int(self.hypotheses) and 1 <= self.hypotheses <= MAX_HYPOTHESES):
            out.append(f"hypotheses must be in 1..{MAX_HYPOTHESES}")
        if not (_is_real(self.guard_deg) and 0.0 <= self.guard_deg <= 180.0):
            out.append("guard_deg must be a finite angle in 0..180 degrees")
        if not (_is_real(self.max_jump_deg) and 0.0 < self.max_jump_deg <= 180.0):
            out.append("max_jump_deg must be a finite angle in (0, 180] degrees")
        if not isinstance(self.flip, bool) or not isinstance(self.mirror_average, bool):
            out.append("flip and mirror_average must be booleans")
        return out

    def with_overrides(self, **overrides: Any) -> LoopSettings:
        """These settings with the given fields replaced; ``None`` values keep the field
        (so optional flags and ``ISPA_DEFAULT_*`` variables pass straight through). A
        scalar ``tau_deg`` applies to every axis."""
        given = {k: v for k, v in overrides.items() if v is not None}
        unknown = set(given) - {f.name for f in fields(self)}
        if unknown:
            raise TypeError(f"unknown loop settings: {', '.join(sorted(unknown))}")
        if "tau_deg" in given and not isinstance(given["tau_deg"], tuple | list):
            given["tau_deg"] = (float(given["tau_deg"]),) * 3
        if "tau_deg" in given:
            given["tau_deg"] = tuple(float(t) for t in given["tau_deg"])
        for k in ("guard_deg", "max_jump_deg"):
            if k in given:
                given[k] = float(given[k])
        return replace(self, **given)

    def to_manifest(self) -> dict[str, Any]:
        """The ``loop`` block of a manifest (every field)."""
        d = asdict(self)
        d["tau_deg"] = list(self.tau_deg)
        return d

    @classmethod
    def from_manifest(cls, block: Any) -> LoopSettings:
        """Settings from a manifest's ``loop`` block (None or absent: the defaults);
        missing fields keep the defaults, unknown ones are an error."""
        if block is None:
            return cls()
        if not isinstance(block, dict):
            raise InvalidLoopSettings("the manifest's loop block must be an object")
        try:
            return cls().with_overrides(**block)
        except TypeError as exc:
            raise InvalidLoopSettings(f"the manifest's loop block: {exc}") from exc

    def label(self) -> str:
        """Short description, e.g. ``5 iterations, τ 1°, 2 hypotheses, max jump 45°``."""
        tau = self.tau_deg[0] if len(set(self.tau_deg)) == 1 else list(self.tau_deg)
        parts = [
            f"{self.max_iterations} iteration{'s' * (self.max_iterations != 1)}",
            f"τ {tau:g}°" if isinstance(tau, float) else f"τ {tau}°",
            f"{self.hypotheses} hypothes{'e' if self.hypotheses != 1 else 'i'}s",
            f"max jump {self.max_jump_deg:g}°",
        ]
        if self.flip:
            parts.append("flip")
        if self.guard_deg:
            parts.append(f"guard {self.guard_deg:g}°")
        if self.mirror_average:
            parts.append("mirror average")
        return ", ".join(parts)


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
