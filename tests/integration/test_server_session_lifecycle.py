"""Session expiry and transparent rebuilds (tiny TTL), and a full metrics scrape.

A session id carries its template and options, so a call with an id whose session
this replica no longer holds (expired, evicted, closed, or made by another replica)
rebuilds the session instead of failing: the client only pays one renderer warm-up.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import grpc
import numpy as np
import pytest
from conftest import RunningServer, png, running_server, test_settings
from prometheus_client.parser import text_string_to_metric_families

from ispa.pose.v1 import pose_pb2, pose_pb2_grpc
from ispa_client import PoseClient
from ispa_server.calls import SESSION_HEADER
from ispa_server.sessions import SessionOptions, SessionSpec, encode_session_id

TTL_S = 0.4


IMAGE = np.random.default_rng(1).integers(0, 256, (96, 128, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def ttl_server() -> Iterator[RunningServer]:
    """A server whose sessions expire after 0.4 s idle (swept every 0.2 s)."""
    with running_server(test_settings(session_ttl_s=TTL_S, max_sessions=4)) as s:
        yield s


def wait_for(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def test_expired_session_is_rebuilt_transparently(ttl_server: RunningServer) -> None:
    s = ttl_server
    with PoseClient(s.target, timeout=60) as client:
        session = client.session("chair", max_iterations=1)
        first = session.align(IMAGE)
        store = s.store
        assert session.session_id in store
        ttl_before = s.sample("ispa_session_evictions_total", reason="ttl")
        rebuilds_before = s.sample("ispa_session_rebuilds_total")
        assert wait_for(lambda: session.session_id not in store), "session did not expire"
        assert s.sample("ispa_session_evictions_total", reason="ttl") >= ttl_before + 1
        again = session.align(IMAGE)  # same id, no error: rebuilt from the id
        assert s.sample("ispa_session_rebuilds_total") == rebuilds_before + 1
        assert again.viewpoint == first.viewpoint  # same template, options and image
        assert session.session_id in store
        session.close()
        assert session.session_id not in store


def test_closed_or_foreign_ids_are_rebuilt_too(ttl_server: RunningServer) -> None:
    s = ttl_server
    options = SessionOptions(160, (2.0, 2.0, 2.0), 2, 1, False, 0.0, 180.0, False)
    foreign = encode_session_id(SessionSpec("sofa-sofa2", options))  # "another replica's"
    with grpc.insecure_channel(s.target) as ch:
        stub = pose_pb2_grpc.PoseServiceStub(ch)
        md = ((SESSION_HEADER, foreign),)
        req = pose_pb2.AlignRequest(session_id=foreign, image=pose_pb2.Image(encoded=png(IMAGE)))
        resp = stub.Align(req, metadata=md, timeout=60)
        assert resp.template_id == "sofa-sofa2" and resp.iterations <= 2
        stub.CloseSession(pose_pb2.CloseSessionRequest(session_id=foreign), metadata=md)
        assert stub.Align(req, metadata=md, timeout=60).template_id == "sofa-sofa2"


EXPECTED_SERIES = {
    # name → labels that must have a non-zero sample
    "ispa_requests_total": {"grpc_method": "Align", "grpc_code": "OK"},
    "ispa_request_duration_seconds_count": {"grpc_method": "Align", "grpc_code": "OK"},
    "ispa_alignment_iterations_count": {},
    "ispa_iterations_total": {},
    "ispa_render_seconds_count": {},
    "ispa_session_evictions_total": {"reason": "ttl"},
    "ispa_session_rebuilds_total": {},
}
NETWORKS = ("correspondence", "coarse", "disparity", "pose")


def test_metrics_scrape_has_every_series(ttl_server: RunningServer) -> None:
    s = ttl_server
    with PoseClient(s.target, timeout=60) as client:
        session = client.session("chair", max_iterations=2, tau=0.0)
        session.align(IMAGE)
        assert wait_for(lambda: session.session_id not in s.store)
        session.align(IMAGE)  # rebuilt
        samples: dict[str, list[Any]] = {}
        for family in text_string_to_metric_families(s.scrape()):
            for sample in family.samples:
                samples.setdefault(sample.name, []).append(sample)
        session.close()

    def value(name: str, **labels: str) -> float:
        return sum(
            x.value
            for x in samples.get(name, [])
            if all(x.labels.get(k) == v for k, v in labels.items())
        )

    for name, labels in EXPECTED_SERIES.items():
        assert value(name, **labels) > 0, (name, labels)
    for net in NETWORKS:
        assert value("ispa_inference_seconds_count", network=net) > 0, net
        assert value("ispa_inference_batch_size_count", network=net) > 0, net
    assert value("ispa_active_sessions") >= 1
    assert value("ispa_alignment_iterations_sum") >= 4
    assert "ispa_alignments_cancelled_total" in samples
    assert "ispa_iterations_after_cancel_total" in samples


def test_lazy_sessions_are_built_by_their_first_call() -> None:
    with (
        running_server(test_settings(lazy_sessions=True, metrics_port=None)) as s,
        PoseClient(s.target, timeout=60) as client,
    ):
        session = client.session("chair", max_iterations=1)
        assert len(s.store) == 0 and session.session_id not in s.store
        with pytest.raises(Exception, match="(?i)template"):
            client.session("no-such-category")  # still validated up front
        assert session.align(IMAGE).iterations == 1
        assert session.session_id in s.store and len(s.store) == 1
