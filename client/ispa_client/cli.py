"""``ispa``: command-line access to an ispa server.

    ispa health
    ispa templates [--category chair]
    ispa align IMAGE --category chair [--box x0,y0,x1,y1] [--tau a[,b,c]]
               [--max-iterations N] [--start az,el,tilt] [--overlay OUT.png] [--json]
    ispa localize FRAME REFERENCE --category chair [--json]
    ispa localize --simulate --mesh MESH --reference IMAGE --category chair
                  [--strip OUT.png] [--start az,el,tilt] [--steps N] [--tau a[,b,c]]
    ispa parts IMAGE --category chair --out labels.png [--overlay OUT.png] [--json]

``localize --simulate`` plays the camera itself: it renders MESH from the camera's
viewpoint, asks the server how to move, moves, and repeats. The simulated camera
(rendering) is the lab's (``ispa_lab.localization``), found through the
``ispa.simulators`` entry point, so it needs the lab extra installed next to the client.

The server is ``--server`` or ``$ISPA_SERVER`` (default localhost:50051), the
bearer token ``--token`` or ``$ISPA_TOKEN``. Human-readable output by default
(with a progress line per iteration when stderr is a terminal); ``--json`` prints
one JSON document on stdout. Exit status: 0 success, 1 error (one line on
stderr), 2 usage error.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ispa_client.client import DEFAULT_TARGET, PoseClient
from ispa_client.errors import IspaError
from ispa_client.images import load_rgb
from ispa_client.localization import (
    CONTROLLERS,
    DEFAULT_STEPS,
    DEFAULT_SURVEY,
    DEFAULT_TAU,
    survey_frames,
)
from ispa_client.overlay import DEFAULT_MAX_SIDE
from ispa_client.types import AlignmentResult, AlignmentStep, ServingStatus, Viewpoint


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    # Not parser.set_defaults: it would rewrite the shared parent actions' SUPPRESS.
    args.json = getattr(args, "json", False)
    server = getattr(args, "server", None) or os.environ.get("ISPA_SERVER") or DEFAULT_TARGET
    token = getattr(args, "token", None) or os.environ.get("ISPA_TOKEN") or None
    timeout = getattr(args, "timeout", 30.0)
    try:
        with PoseClient(server, timeout=timeout, token=token) as client:
            status: int = args.handler(client, args)
            return status
    except IspaError as exc:
        _fail(str(exc))
    except OSError as exc:
        _fail(f"{exc.filename or ''}: {exc.strerror or exc}" if exc.filename else str(exc))
    except KeyboardInterrupt:
        return 130
    return 1


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for tests and shell-completion tools)."""
    common = argparse.ArgumentParser(add_help=False)
    # SUPPRESS so that a value given before the subcommand is not reset after it.
    common.add_argument(
        "--server",
        default=argparse.SUPPRESS,
        help=f"host:port (default $ISPA_SERVER or {DEFAULT_TARGET})",
    )
    common.add_argument(
        "--token", default=argparse.SUPPRESS, help="bearer token (default $ISPA_TOKEN)"
    )
    common.add_argument(
        "--timeout",
        type=float,
        default=argparse.SUPPRESS,
        help="deadline per call in seconds (default 30)",
    )
    common.add_argument(
        "--json", action="store_true", default=argparse.SUPPRESS, help="print machine-readable JSON"
    )

    parser = argparse.ArgumentParser(
        prog="ispa", description=__doc__.split("\n\n")[0], parents=[common]
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("health", parents=[common], help="check the server's health")
    p.add_argument("--service", default="", help="health service name (default: whole server)")
    p.set_defaults(handler=_health)

    p = sub.add_parser("templates", parents=[common], help="list templates")
    p.add_argument("--category", default=None)
    p.set_defaults(handler=_templates)

    p = sub.add_parser("align", parents=[common], help="estimate an object's viewpoint")
    p.add_argument("image", help="JPEG/PNG/WebP file")
    _add_target(p)
    p.add_argument(
        "--box",
        type=_floats(4),
        default=None,
        metavar="x0,y0,x1,y1",
        help="object box in pixels (x right, y down, origin top-left)",
    )
    p.add_argument(
        "--tau",
        type=_tau,
        default=None,
        metavar="a[,b,c]",
        help="stop tolerance in degrees (one value or az,el,tilt)",
    )
    p.add_argument("--max-iterations", type=int, default=None, metavar="N")
    p.add_argument(
        "--hypotheses",
        type=_at_least_one,
        default=None,
        metavar="K",
        help="refine the top-K coarse viewpoints (default: the server's)",
    )
    p.add_argument(
        "--flip",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also refine each coarse viewpoint turned by 180 degrees (default: the server's)",
    )
    p.add_argument(
        "--guard",
        type=float,
        default=None,
        metavar="DEG",
        help="the consensus guard in degrees, 0 off (default: the server's)",
    )
    p.add_argument(
        "--max-jump",
        type=float,
        default=None,
        metavar="DEG",
        help="end a hypothesis before a later step turning the azimuth more than DEG, "
        "180 off (default: the server's)",
    )
    p.add_argument(
        "--mirror-average",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="average every step with the mirrored photo against the mirrored render "
        "(better on plain backgrounds, ~1.4x the time; default: the server's)",
    )
    p.add_argument(
        "--start",
        type=_floats(3),
        default=None,
        metavar="az,el,tilt",
        help="start viewpoint in degrees (skips the coarse classifier)",
    )
    _add_overlay(p, "a picture of the alignment")
    p.set_defaults(handler=_align)

    p = sub.add_parser(
        "localize", parents=[common], help="how to move the camera so FRAME matches REFERENCE"
    )
    p.add_argument("frame", nargs="?")
    p.add_argument("reference", nargs="?")
    _add_target(p)
    p.add_argument("--frame-box", type=_floats(4), default=None, metavar="x0,y0,x1,y1")
    p.add_argument("--reference-box", type=_floats(4), default=None, metavar="x0,y0,x1,y1")
    p.add_argument(
        "--tau",
        type=_tau,
        default=None,
        metavar="a[,b,c]",
        help=f"tolerance in degrees (with --simulate: stop once every |move| < tau, default {DEFAULT_TAU:g})",
    )
    sim = p.add_argument_group("simulation (needs the lab extra)")
    sim.add_argument(
        "--simulate", action="store_true", help="play the camera around --mesh until aligned"
    )
    sim.add_argument("--mesh", metavar="MESH", help="the object the simulated camera sees")
    sim.add_argument(
        "--mesh-frame",
        default="z,-y",
        metavar="UP,FRONT",
        help="the mesh file's up and front axes (default z,-y: the canonical frame)",
    )
    sim.add_argument(
        "--reference", dest="reference_image", metavar="IMAGE", help="the reference image"
    )
    sim.add_argument(
        "--start",
        type=_floats(3),
        default=None,
        metavar="az,el,tilt",
        help="camera's start viewpoint in degrees (default: drawn from --seed)",
    )
    sim.add_argument(
        "--steps",
        type=_at_least_one,
        default=DEFAULT_STEPS,
        metavar="N",
        help=f"at most N moves after the survey (default {DEFAULT_STEPS})",
    )
    sim.add_argument(
        "--backgrounds",
        action="append",
        default=None,
        metavar="DIR",
        help="background photos (default /usr/share/backgrounds/mate/nature if present)",
    )
    sim.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="fused",
        help="fused (default): move by the consensus of every frame's estimate, carried "
        "by the camera's own motion; gated: by each answer unless it contradicts that "
        "consensus; latest: by each answer as the server gives it",
    )
    sim.add_argument(
        "--survey",
        type=survey_frames,
        default=DEFAULT_SURVEY,
        metavar="N",
        help="first circle the object: N frames 360/N degrees apart, so that the camera "
        f"knows where it started from views all around (default {DEFAULT_SURVEY}; 0 = head "
        "straight for the reference)",
    )
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--strip", metavar="OUT.png", help="write the camera's view at every step")
    p.set_defaults(handler=_localize)

    p = sub.add_parser("parts", parents=[common], help="transfer part labels to an image")
    p.add_argument("image")
    _add_target(p)
    p.add_argument("--box", type=_floats(4), default=None, metavar="x0,y0,x1,y1")
    p.add_argument(
        "--out",
        required=True,
        metavar="labels.png",
        help="where to write the 8-bit label PNG (0 = background)",
    )
    _add_overlay(p, "the image with the parts in colour and a legend too")
    p.set_defaults(handler=_parts)
    return parser


def _add_overlay(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--overlay", default=None, metavar="OUT.jpg",
        help=f"write {what} (JPEG when the name ends in .jpg; longest side "
        f"{DEFAULT_MAX_SIDE} px unless --full-resolution)",
    )  # fmt: skip
    p.add_argument(
        "--full-resolution", action="store_true", help="draw the overlay at the photo's own size"
    )


def _add_target(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--category", help="chair, sofa, diningtable, bed, ...")
    g.add_argument("--template-id", help="a template id from `ispa templates`")


# --- commands ------------------------------------------------------------------


def _health(client: PoseClient, args: argparse.Namespace) -> int:
    status = client.health(args.service)
    if args.json:
        _print_json({"status": status.name})
    else:
        _out(status.name)
    return 0 if status == ServingStatus.SERVING else 1


def _templates(client: PoseClient, args: argparse.Namespace) -> int:
    templates = client.templates(args.category)
    if args.json:
        _print_json([jsonable(t) for t in templates])
        return 0
    rows = [("ID", "CATEGORY", "SYM", "PARTS", "LICENCE")]
    for t in templates:
        rows.append(
            (
                t.id + (" *" if t.is_default else ""),
                t.category,
                _symmetry(t.symmetry_order),
                ",".join(t.part_names),
                t.licence,
            )
        )
    _print_table(rows)
    return 0


def _align(client: PoseClient, args: argparse.Namespace) -> int:
    start = Viewpoint(*args.start) if args.start else None
    with client.session(
        args.category,
        template_id=args.template_id,
        coarse_hypotheses=args.hypotheses,
        flip_hypotheses=args.flip,
        consensus_guard_deg=args.guard,
        max_jump_deg=args.max_jump,
        mirror_average=args.mirror_average,
    ) as s:
        kwargs: dict[str, Any] = dict(
            box=args.box,
            tau=args.tau,
            max_iterations=args.max_iterations,
            start=start,
            return_silhouette=args.overlay is not None,
        )
        if not args.json and sys.stderr.isatty():
            stream = s.align_stream(args.image, **kwargs)
            for step in stream:
                _err(_progress(step))
            result = stream.result()
        else:
            result = s.align(args.image, **kwargs)
    if args.overlay:
        from ispa_client.overlay import render_overlay, save_picture

        side = None if args.full_resolution else DEFAULT_MAX_SIDE
        save_picture(render_overlay(load_rgb(args.image), result, args.box, max_side=side),
                     args.overlay)  # fmt: skip
    if args.json:
        _print_json(jsonable(result))
    else:
        _print_alignment(result)
    return 0


def _localize(client: PoseClient, args: argparse.Namespace) -> int:
    if args.simulate:
        return _simulate(client, args)
    if not (args.frame and args.reference) or args.reference_image or args.mesh:
        _err("ispa: error: localize needs FRAME and REFERENCE (or --simulate --mesh --reference)")
        return 2
    if args.template_id:
        with client.session(template_id=args.template_id) as s:
            rel = s.relative_viewpoint(
                args.frame,
                args.reference,
                frame_box=args.frame_box,
                reference_box=args.reference_box,
                tau=args.tau,
            )
    else:
        rel = client.relative_viewpoint(
            args.frame,
            args.reference,
            category=args.category,
            frame_box=args.frame_box,
            reference_box=args.reference_box,
            tau=args.tau,
        )
    if args.json:
        _print_json(jsonable(rel))
        return 0
    d = rel.delta
    _print_table(
        [
            ("", "AZIMUTH", "ELEVATION", "TILT"),
            ("frame", *_angles(rel.frame)),
            ("reference", *_angles(rel.reference)),
            ("move by", f"{d.azimuth:+.1f}", f"{d.elevation:+.1f}", f"{d.tilt:+.1f}"),
        ]
    )
    _out("aligned" if rel.aligned else "not aligned")
    return 0


_SIMULATE_NEEDS = (
    "--simulate runs the renderer: install the lab next to the client "
    "(from the repository: pip install -e '.[lab]')"
)
SIMULATORS = "ispa.simulators"
"""Entry-point group of the simulated camera (``localize``); the lab registers it, so the
client never imports the lab (or the server) itself."""


def _load_simulator() -> Callable[..., Any]:
    """The ``localize`` simulator plugged in by the lab; ImportError when it is missing."""
    from importlib.metadata import entry_points

    found = list(entry_points(group=SIMULATORS, name="localize"))
    if not found:
        raise ImportError(f"no {SIMULATORS!r} entry point named 'localize'")
    return found[0].load()  # type: ignore[no-any-return]


_DEFAULT_BACKGROUNDS = "/usr/share/backgrounds/mate/nature"


def _simulate(client: PoseClient, args: argparse.Namespace) -> int:
    if args.frame or args.reference or not (args.mesh and args.reference_image):
        _err("ispa: error: localize --simulate needs --mesh MESH and --reference IMAGE only")
        return 2
    try:
        simulate_with_service = _load_simulator()
    except ImportError as exc:
        _fail(f"{_SIMULATE_NEEDS} ({exc})")
        return 1
    up, _, front = args.mesh_frame.partition(",")
    backgrounds = args.backgrounds
    if backgrounds is None:
        backgrounds = [_DEFAULT_BACKGROUNDS] if os.path.isdir(_DEFAULT_BACKGROUNDS) else []
    with open(args.reference_image, "rb") as f:
        reference = f.read()
    with client.session(args.category, template_id=args.template_id) as s:
        symmetry = next(t.symmetry_order for t in client.templates() if t.id == s.template_id)
        sim = simulate_with_service(
            s,
            symmetry,
            args.mesh,
            reference,
            reference_box=args.reference_box,
            start=Viewpoint(*args.start) if args.start else None,
            tau=args.tau or DEFAULT_TAU,
            max_steps=args.steps,
            controller=args.controller,
            survey=args.survey,
            backgrounds=backgrounds,
            seed=args.seed,
            up=up,
            front=front or "-y",
        )
    ep = sim.episode
    if args.strip:
        from PIL import Image

        from ispa_client.overlay import save_picture

        save_picture(Image.fromarray(sim.strip), args.strip)
    steps = [
        {
            "camera": _vp_dict(st.camera),
            "estimate": _vp_dict(st.answer.frame),
            "move": dict(zip(("azimuth", "elevation", "tilt"), st.move, strict=True)),
            "moved": st.moved,
        }
        for st in ep.steps
    ]
    if args.json:
        _print_json(
            {
                "reference_estimate": _vp_dict(ep.reference),
                "start": _vp_dict(ep.start),
                "final": _vp_dict(ep.final),
                "steps": steps,
                "converged": ep.converged,
                "calls": sim.calls,
                "strip": args.strip,
            }
        )
        return 0
    rows = [("STEP", "CAMERA az/el/tilt", "ESTIMATE az/el/tilt", "MOVE")]
    for i, (st, d) in enumerate(zip(ep.steps, steps, strict=True)):
        m = st.move
        rows.append(
            (
                str(i),
                "/".join(_angles(_client_vp(st.camera))),
                "/".join(_angles(_client_vp(st.answer.frame))),
                f"{m[0]:+.1f},{m[1]:+.1f},{m[2]:+.1f}" if d["moved"] else "stay",
            )
        )
    _print_table(rows)
    end = ep.final
    state = "aligned" if ep.converged else "not aligned"
    _out(
        f"{state} after {len(ep.steps)} steps: camera at az {end.azimuth:.1f} "
        f"el {end.elevation:.1f} tilt {end.tilt:.1f}; reference estimated at "
        f"{'/'.join(_angles(_client_vp(ep.reference)))}"
    )
    if args.strip:
        _out(f"wrote {args.strip}")
    return 0


def _vp_dict(v: Any) -> dict[str, float]:
    return {k: round(float(getattr(v, k)), 2) for k in ("azimuth", "elevation", "tilt")}


def _client_vp(v: Any) -> Viewpoint:
    return Viewpoint(v.azimuth, v.elevation, v.tilt)


def _parts(client: PoseClient, args: argparse.Namespace) -> int:
    with client.session(args.category, template_id=args.template_id) as s:
        parts = s.transfer_parts(args.image, args.box)
    with open(args.out, "wb") as f:
        f.write(parts.label_png)
    if args.overlay:
        from ispa_client.overlay import render_parts_overlay, save_picture

        side = None if args.full_resolution else DEFAULT_MAX_SIDE
        picture = render_parts_overlay(load_rgb(args.image), parts.labels, parts.part_names,
                                       max_side=side)  # fmt: skip
        save_picture(picture, args.overlay)
    counts = np.bincount(parts.labels.ravel(), minlength=len(parts.part_names) + 1)
    pixels = {name: int(counts[i + 1]) for i, name in enumerate(parts.part_names)}
    if args.json:
        out = jsonable(parts)
        out.update(out=args.out, pixels=pixels, background_pixels=int(counts[0]))
        _print_json(out)
        return 0
    _print_table(
        [("LABEL", "PART", "PIXELS")]
        + [(str(i + 1), n, str(pixels[n])) for i, n in enumerate(parts.part_names)]
    )
    _out(f"wrote {args.out} ({parts.labels.shape[1]}x{parts.labels.shape[0]})")
    if args.overlay:
        _out(f"wrote {args.overlay}")
    return 0


# --- output --------------------------------------------------------------------


def jsonable(obj: Any) -> Any:
    """Dataclass results -> JSON-ready values; bytes and arrays are left out."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: jsonable(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if not isinstance(getattr(obj, f.name), (bytes, np.ndarray))
        }
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


def _print_json(value: Any) -> None:
    _out(json.dumps(value, indent=2))


def _print_table(rows: Sequence[Sequence[str]]) -> None:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        _out("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())


def _print_alignment(r: AlignmentResult) -> None:
    _print_table(
        [
            ("", "AZIMUTH", "ELEVATION", "TILT"),
            ("coarse", *_angles(r.coarse)),
            ("final", *_angles(r.viewpoint)),
        ]
    )
    state = "converged" if r.converged else "not converged"
    _out(
        f"{state} after {r.iterations} iterations, score {r.score:.2f}, {r.timings.total_ms:.0f} ms"
    )
    if r.reliability is not None:
        _out(
            f"reliability {r.reliability:.2f} (estimated probability that the final viewpoint "
            f"is within {r.reliability_criterion_deg:.0f}° of the truth)"
        )
    if r.guarded:
        _out("final = the direct classifier's estimate (the consensus guard: the loop walked away)")
    alt = r.runner_up()
    if alt is not None:
        v = alt.viewpoint
        _out(
            f"runner-up: hypothesis {alt.index}, az {v.azimuth:.1f} el {v.elevation:.1f} "
            f"tilt {v.tilt:.1f}, score {alt.score:.2f} (of {len(r.hypotheses)} hypotheses)"
        )


def _progress(step: AlignmentStep) -> str:
    u, d = step.updated, step.delta
    hyp = f"h{step.hypothesis} " if step.hypothesis else ""
    return (
        f"{hyp}it {step.index + 1:2d}  az {u.azimuth:7.1f}  el {u.elevation:6.1f}  "
        f"tilt {u.tilt:6.1f}  delta ({d.azimuth:+.1f}, {d.elevation:+.1f}, "
        f"{d.tilt:+.1f})  {step.timings.total_ms:.0f} ms"
    )


def _angles(v: Viewpoint) -> tuple[str, str, str]:
    return f"{v.azimuth:.1f}", f"{v.elevation:.1f}", f"{v.tilt:.1f}"


def _symmetry(order: int) -> str:
    return "inf" if order == 0 else "none" if order == 1 else f"{order}"


def _fail(message: str) -> None:
    _err(f"ispa: error: {message.splitlines()[0] if message else 'failed'}")


# The only two places that print: this module is the CLI (ruff T20 applies elsewhere).
def _out(text: str) -> None:
    print(text)  # noqa: T201


def _err(text: str) -> None:
    print(text, file=sys.stderr)  # noqa: T201


# --- argument types ------------------------------------------------------------


def _floats(n: int) -> Any:
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers") from None
        if len(values) != n:
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers")
        return values

    return parse


def _whole_number(ok: Callable[[int], bool], expected: str) -> Callable[[str], int]:
    """An argparse type: a whole number for which ``ok`` holds."""

    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError("expected a whole number") from None
        if not ok(n):
            raise argparse.ArgumentTypeError(f"expected {expected}")
        return n

    return parse


_at_least_one = _whole_number(lambda n: n >= 1, "at least 1")


def _tau(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("expected 1 or 3 comma-separated degrees") from None
    if len(values) == 1:
        values = values * 3
    if len(values) != 3 or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError("expected 1 or 3 comma-separated degrees >= 0")
    return values


if __name__ == "__main__":
    sys.exit(main())
