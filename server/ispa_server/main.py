"""``ispa-server``: run one replica of the PoseService.

Every setting of :class:`~ispa_server.settings.ServerSettings` can be given as an
``ISPA_<NAME>`` environment variable; the flags below override the environment.

Example
-------
::

    ispa-server --port 50051 --metrics-port 9464 --models-dir models --templates-dir templates
    ISPA_MAX_SESSIONS=64 ISPA_TOKEN=s3cret ispa-server
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import Any

from pydantic import ValidationError

from ispa_server.settings import ServerSettings

log = logging.getLogger("ispa_server.main")

_FLAGS: tuple[tuple[str, str, Any, str], ...] = (
    # (flag, settings field, type, help)
    ("--host", "host", str, "address to bind"),
    ("--port", "port", int, "gRPC port (0 = any free port)"),
    ("--metrics-port", "metrics_port", int, "Prometheus port (0 = any free port)"),
    ("--models-dir", "models_dir", str, "folder with manifest.json and the ONNX networks"),
    ("--templates-dir", "templates_dir", str, "template store (registry.json)"),
    ("--max-sessions", "max_sessions", int, "most sessions held at once"),
    ("--session-ttl", "session_ttl_s", float, "idle seconds before a session is closed"),
    ("--max-workers", "max_workers", int, "RPC threads"),
    ("--max-concurrent-rpcs", "max_concurrent_rpcs", int, "calls accepted at once (shed beyond)"),
    ("--max-batch", "max_batch", int, "largest inference batch (rows)"),
    ("--max-delay-ms", "max_delay_ms", float, "batching delay, milliseconds"),
    ("--render-processes", "render_processes", int, "render worker processes (0 = in-process)"),
    ("--render-timeout", "render_timeout_s", float, "longest one template frame may take, s"),
    ("--max-message-bytes", "max_message_bytes", int, "largest gRPC message, bytes"),
    ("--max-image-pixels", "max_image_pixels", int, "largest image, width*height pixels"),
    ("--grace-period", "grace_period_s", float, "seconds in-flight calls get on SIGTERM"),
    ("--drain-delay", "drain_delay_s", float, "seconds to report NOT_SERVING before stopping"),
    ("--token", "token", str, "require 'authorization: Bearer <token>'"),
    ("--tls-cert", "tls_cert", str, "PEM certificate chain (TLS with --tls-key)"),
    ("--tls-key", "tls_key", str, "PEM private key"),
    ("--log-level", "log_level", str, "DEBUG, INFO, WARNING or ERROR"),
    ("--inference-threads", "inference_threads", int, "onnxruntime threads per network"),
)
_SWITCHES: tuple[tuple[str, str, str], ...] = (
    # (flag, boolean settings field, help); each also gets its --no- form
    ("--batching", "batching", "batch network calls across sessions (default: on)"),
    ("--lazy-sessions", "lazy_sessions", "build a session on its first call, not in CreateSession"),
)


def parse_args(argv: Sequence[str] | None) -> dict[str, Any]:
    """The flags given on the command line, as ServerSettings keyword arguments."""
    parser = argparse.ArgumentParser(
        prog="ispa-server",
        description="Serve ispa.pose.v1.PoseService (settings also from ISPA_* variables).",
    )
    for flag, field, kind, text in _FLAGS:
        parser.add_argument(flag, dest=field, type=kind, default=argparse.SUPPRESS, help=text)
    for flag, field, text in _SWITCHES:  # --flag / --no-flag
        parser.add_argument(
            flag,
            dest=field,
            action=argparse.BooleanOptionalAction,
            default=argparse.SUPPRESS,
            help=text,
        )
    parser.add_argument(
        "--no-metrics",
        dest="metrics_port",
        action="store_const",
        const=None,
        default=argparse.SUPPRESS,
        help="do not serve Prometheus metrics",
    )
    return vars(parser.parse_args(argv))


def main(argv: Sequence[str] | None = None) -> int:
    """Run a replica until SIGTERM/SIGINT; returns the process exit status."""
    overrides = parse_args(argv)
    try:
        settings = ServerSettings(**overrides)
    except ValidationError as exc:
        sys.stderr.write(f"ispa-server: invalid settings:\n{exc}\n")
        return 2

    from ispa_server.app import IspaServer, install_signal_handlers
    from ispa_server.calls import configure_logging

    configure_logging(settings.log_level)
    server = IspaServer(settings)
    try:
        server.start(load=False)
    except OSError:
        log.exception("cannot start")
        return 1
    install_signal_handlers(server)
    try:
        server.load()
    except Exception:
        log.exception("cannot load models or templates; stopping")
        server.stop(grace=0)
        return 1
    # Poll: a signal the kernel delivers to a worker thread only sets Python's flag, and
    # an untimed wait in the main thread would never run the handler.
    while not server.wait(timeout=0.5):
        pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
