"""Load and soak: 16 concurrent clients on 16 sessions against an ``ispa-server`` process.

Zero errors are allowed, the latency p99 is reported, and the server's resident
memory at the end of the soak must be within 10% of its RSS after the warm-up (both
measured under load). The quick size runs in CI; the two-minute soak is ``slow``
(``make test-full``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import MODELS, TEMPLATES, HeldOutPhoto, png

from ispa_lab.loadgen import ServerProcess, align_request, soak

CLIENTS = 16


@pytest.mark.parametrize(
    ("warmup_s", "duration_s"),
    [
        pytest.param(6.0, 14.0, id="quick"),
        pytest.param(20.0, 130.0, id="full", marks=pytest.mark.slow),
    ],
)
def test_sixteen_clients_soak_without_errors_or_memory_growth(
    heldout_chair: HeldOutPhoto, warmup_s: float, duration_s: float, record_property
) -> None:
    req = align_request(png(heldout_chair.rgb), heldout_chair.box, max_iterations=3, tau=0.0)
    args = ["--models-dir", str(MODELS), "--templates-dir", str(TEMPLATES), "--no-metrics"]
    with ServerProcess(args, log_level="WARNING") as srv:
        res = soak(
            srv.pid,
            srv.target,
            req,
            clients=CLIENTS,
            warmup_s=warmup_s,
            duration_s=duration_s,
            sample_every_s=1.0,
        )
        assert srv.proc is not None and srv.proc.poll() is None, "the server died under load"
        problems = [d for d in srv.log_lines() if d.get("level") in ("ERROR", "CRITICAL")]
    summary = res.summary()
    record_property("load", json.dumps(summary))
    print(f"{CLIENTS} clients, {duration_s:.0f} s after {warmup_s:.0f} s warm-up: {summary}")
    load = res.load
    assert load.errors == {}, load.errors
    assert not problems, problems[:3]
    assert len({c.client for c in load.ok}) == CLIENTS  # every client made progress
    assert len(load.ok) >= 2 * CLIENTS
    assert np.isfinite(load.percentile(99))
    assert res.growth_ratio <= 1.10, summary
