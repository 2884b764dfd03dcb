"""The ``suction-grasp`` command line.

Built in: ``predict`` (send a depth file, print the ranked grasps, optionally draw
them), ``health`` and ``models``. Other installed packages add subcommands through
the entry-point group ``suction_grasp.commands``: each entry point names a callable
``register(subparsers)`` that adds its parser with ``set_defaults(func=...)``, where
``func(args) -> int`` returns the exit code. The client never imports them itself.

Exit codes: 0 success, 1 the service answered an error or could not be reached,
2 usage or unreadable input files.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from importlib import metadata
from typing import Any

import httpx
import numpy as np

from clients import _core
from clients.depth_io import read_depth, read_mask
from clients.errors import APIConnectionError, APIError, GraspClientError
from clients.extrinsics import load_extrinsics
from clients.intrinsics import load_intrinsics
from clients.sync_client import GraspClient
from clients.table import format_grasp_table, format_models_table, format_score_table
from service.schemas import DEFAULT_DEPTH_SCALE, DEFAULT_TOP_K, MAX_TOP_K

PROG = "suction-grasp"
COMMAND_GROUP = "suction_grasp.commands"
BUILTIN_COMMANDS = ("predict", "score", "health", "models")

EXIT_OK = 0
EXIT_API_ERROR = 1
EXIT_USAGE = 2

logger = logging.getLogger(__name__)


class CommandError(Exception):
    """A failure a command reports as one line on stderr, with its exit code."""

    def __init__(self, message: str, exit_code: int = EXIT_USAGE) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def _version() -> str:
    try:
        return metadata.version("suction-grasp")
    except metadata.PackageNotFoundError:
        return "unknown"


def _positive_int(text: str) -> int:
    value = int(text)
    if not 1 <= value <= MAX_TOP_K:
        raise argparse.ArgumentTypeError(f"must be between 1 and {MAX_TOP_K}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError("must be positive")
    return value


def _connection_options() -> argparse.ArgumentParser:
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_argument_group("service")
    group.add_argument(
        "--url",
        default=None,
        help=f"service root (default ${_core.BASE_URL_ENV} or {_core.DEFAULT_BASE_URL})",
    )
    group.add_argument(
        "--api-key", default=None, help=f"sent as a bearer token (default ${_core.API_KEY_ENV})"
    )
    group.add_argument(
        "--timeout",
        type=_positive_float,
        default=_core.DEFAULT_TIMEOUT_S,
        help="seconds per attempt (default %(default)s)",
    )
    group.add_argument(
        "--retries",
        type=int,
        default=_core.RetryPolicy().max_attempts - 1,
        help="retries after 408/429/503 or connection errors (default %(default)s)",
    )
    return parent


def _add_predict(subparsers: Any, parent: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser(
        "predict",
        parents=[parent],
        help="ranked suction grasps for a depth image",
        description="Send a depth image and print the ranked suction grasps.",
    )
    p.add_argument(
        "depth",
        metavar="DEPTH",
        help="16-bit PNG/TIFF (units of --scale), float TIFF (metres) or .npy",
    )
    p.add_argument(
        "--intrinsics",
        required=True,
        metavar="FILE",
        help="CameraInfo YAML, JSON/YAML {fx, fy, cx, cy, width, height}, or a 3x3 K text file",
    )
    p.add_argument(
        "--extrinsics",
        metavar="FILE",
        help="camera_to_base: 4x4 text, JSON or YAML (default: answer in the camera frame)",
    )
    p.add_argument(
        "--scale",
        type=_positive_float,
        default=None,
        help=f"metres per unit of integer depth (default {DEFAULT_DEPTH_SCALE}); "
        "float depth is metres unless given",
    )
    p.add_argument("--top-k", type=_positive_int, default=DEFAULT_TOP_K)
    p.add_argument(
        "--policy", choices=["learned", "analytic"], default=None, help="default: the server's"
    )
    p.add_argument("--model", default=None, help="name of a loaded model")
    p.add_argument("--mask", metavar="FILE", help="ROI image, nonzero = may be grasped")
    p.add_argument("--depth-range", nargs=2, type=float, metavar=("NEAR", "FAR"))
    p.add_argument(
        "--workspace",
        nargs=6,
        type=float,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="box in the base frame, metres",
    )
    p.add_argument("--min-separation", type=float, metavar="M")
    p.add_argument("--max-approach-angle", type=float, metavar="DEG", dest="max_approach_angle_deg")
    p.add_argument("--cup-radius", type=_positive_float, metavar="M")
    p.add_argument("--request-id", default=None, help="sent as X-Request-ID")
    p.add_argument("--overlay", metavar="PNG", help="draw the grasps on the depth image here")
    p.add_argument("--json", action="store_true", help="print the response as JSON")
    p.set_defaults(func=_run_predict)


def _floats(count: int) -> Callable[[str], list[float]]:
    def parse(text: str) -> list[float]:
        try:
            values = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {count} numbers, got {text!r}") from None
        if len(values) != count:
            raise argparse.ArgumentTypeError(f"expected {count} numbers, got {text!r}")
        return values

    return parse


def _add_score(subparsers: Any, parent: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser(
        "score",
        parents=[parent],
        help="how good is a suction at given points",
        description="Send a depth image and points (pixels or positions) and print each "
        "point's seal, wrench, collision, quality and learned score.",
    )
    p.add_argument("depth", metavar="DEPTH", help="depth image, as for predict")
    p.add_argument("--intrinsics", required=True, metavar="FILE", help="as for predict")
    p.add_argument("--extrinsics", metavar="FILE", help="as for predict")
    p.add_argument("--scale", type=_positive_float, default=None, help="as for predict")
    p.add_argument("--pixel", action="append", type=_floats(2), default=[], metavar="U,V",
                   help="a pixel to score (repeatable)")
    p.add_argument("--position", action="append", type=_floats(3), default=[],
                   metavar="X,Y,Z", help="a position in the answer's frame (repeatable)")
    p.add_argument("--approach", type=_floats(3), default=None, metavar="X,Y,Z",
                   help="approach direction for every point (default: -normal)")
    p.add_argument("--model", default=None, help="name of a loaded model")
    p.add_argument("--mask", metavar="FILE", help="ROI image, nonzero = may be grasped")
    p.add_argument("--cup-radius", type=_positive_float, metavar="M")
    p.add_argument("--request-id", default=None, help="sent as X-Request-ID")
    p.add_argument("--json", action="store_true", help="print the response as JSON")
    p.set_defaults(func=_run_score)


def _add_health(subparsers: Any, parent: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("health", parents=[parent], help="is the service alive and ready")
    p.set_defaults(func=_run_health)


def _add_models(subparsers: Any, parent: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("models", parents=[parent], help="list the loaded models")
    p.add_argument("--json", action="store_true", help="print the response as JSON")
    p.set_defaults(func=_run_models)


def _load_plugins(subparsers: Any) -> None:
    for entry_point in metadata.entry_points(group=COMMAND_GROUP):
        try:
            register: Callable[[Any], None] = entry_point.load()
            register(subparsers)
        except Exception as exc:  # a broken plugin must not take the client down with it
            print(
                f"{PROG}: warning: command plugin {entry_point.name!r} not loaded: {exc}",
                file=sys.stderr,
            )


def build_parser(*, load_plugins: bool = True) -> argparse.ArgumentParser:
    """The argument parser, with the built-in commands and (optionally) the plugins."""
    parser = argparse.ArgumentParser(prog=PROG, description="Suction grasps from depth images.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log requests and retries")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    parent = _connection_options()
    _add_predict(subparsers, parent)
    _add_score(subparsers, parent)
    _add_health(subparsers, parent)
    _add_models(subparsers, parent)
    if load_plugins:
        _load_plugins(subparsers)
    return parser


def _make_client(args: argparse.Namespace) -> GraspClient:
    retries = max(int(args.retries), 0)
    return GraspClient(
        args.url,
        api_key=args.api_key,
        timeout=args.timeout,
        retry=_core.RetryPolicy(max_attempts=retries + 1),
        transport=getattr(args, "transport", None),
    )


def _load_inputs(args: argparse.Namespace) -> tuple[np.ndarray, Any, np.ndarray | None, Any]:
    try:
        depth = read_depth(args.depth)
        height, width = depth.shape
        intrinsics = load_intrinsics(args.intrinsics, width, height)
        camera_to_base = load_extrinsics(args.extrinsics) if args.extrinsics else None
        mask = read_mask(args.mask) if args.mask else None
    except (OSError, ValueError, TypeError) as exc:
        raise CommandError(str(exc)) from exc
    return depth, intrinsics, camera_to_base, mask


def _run_predict(args: argparse.Namespace) -> int:
    depth, intrinsics, camera_to_base, mask = _load_inputs(args)
    # Float files hold metres: only an explicit --scale rescales them.
    if args.scale is not None:
        scale = args.scale
    else:
        scale = DEFAULT_DEPTH_SCALE if depth.dtype.kind in "iu" else 1.0
    options: dict[str, Any] = {"top_k": args.top_k, "scale": scale}
    for name in (
        "policy",
        "model",
        "depth_range",
        "min_separation",
        "max_approach_angle_deg",
        "cup_radius",
    ):
        if getattr(args, name) is not None:
            options[name] = getattr(args, name)
    if args.workspace is not None:
        options["workspace"] = (args.workspace[:3], args.workspace[3:])
    if mask is not None:
        options["mask"] = mask
    with _make_client(args) as client:
        try:
            result = client.predict(
                depth, intrinsics, camera_to_base, request_id=args.request_id, **options
            )
        except ValueError as exc:
            raise CommandError(f"invalid request: {exc}") from exc
    if args.json:
        print(result.response.model_dump_json(indent=2))
    else:
        print(format_grasp_table(result))
    if args.overlay:
        from clients.overlay import save_overlay

        try:
            save_overlay(args.overlay, depth, result, intrinsics, camera_to_base, scale=scale)
        except (OSError, ValueError) as exc:
            raise CommandError(f"cannot write overlay {args.overlay}: {exc}") from exc
        print(f"overlay written to {args.overlay}", file=sys.stderr)
    return EXIT_OK


def _run_score(args: argparse.Namespace) -> int:
    if not args.pixel and not args.position:
        raise CommandError("give at least one --pixel or --position")
    depth, intrinsics, camera_to_base, mask = _load_inputs(args)
    scale = args.scale if args.scale is not None else (
        DEFAULT_DEPTH_SCALE if depth.dtype.kind in "iu" else 1.0)
    approach = {"approach": args.approach} if args.approach is not None else {}
    points = ([{"pixel": p, **approach} for p in args.pixel]
              + [{"position": p, **approach} for p in args.position])
    options: dict[str, Any] = {"scale": scale}
    for name in ("model", "cup_radius"):
        if getattr(args, name) is not None:
            options[name] = getattr(args, name)
    if mask is not None:
        options["mask"] = mask
    with _make_client(args) as client:
        try:
            result = client.score(depth, intrinsics, camera_to_base, points,
                                  request_id=args.request_id, **options)
        except ValueError as exc:
            raise CommandError(f"invalid request: {exc}") from exc
    print(result.model_dump_json(indent=2) if args.json else format_score_table(result))
    return EXIT_OK


def _run_health(args: argparse.Namespace) -> int:
    with _make_client(args) as client:
        health = client.health()
        ready = client.ready()
    print(
        f"{client.config.base_url}: {health.status}"
        + (f" ({health.detail})" if health.detail else "")
        + ("; ready" if ready else "; not ready")
    )
    return EXIT_OK if ready else EXIT_API_ERROR


def _run_models(args: argparse.Namespace) -> int:
    with _make_client(args) as client:
        models = client.models()
    print(models.model_dump_json(indent=2) if args.json else format_models_table(models))
    return EXIT_OK


def _first_command(argv: Sequence[str]) -> str | None:
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: Sequence[str] | None = None, *, transport: httpx.BaseTransport | None = None) -> int:
    """Run the command line; returns the exit code.

    Args:
        argv: arguments without the program name (default ``sys.argv[1:]``).
        transport: an httpx transport for the built-in commands' client (embedding, tests).
    """
    arguments = list(sys.argv[1:] if argv is None else argv)
    # Plugins may import heavy packages; a built-in command does not need them.
    parser = build_parser(load_plugins=_first_command(arguments) not in BUILTIN_COMMANDS)
    try:
        args = parser.parse_args(arguments)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    args.transport = transport
    if args.verbose:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except CommandError as exc:
        print(f"{PROG} {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except APIConnectionError as exc:
        print(f"{PROG} {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_API_ERROR
    except APIError as exc:
        print(f"{PROG} {args.command}: error: the service answered {exc}", file=sys.stderr)
        return EXIT_API_ERROR
    except GraspClientError as exc:
        print(f"{PROG} {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_API_ERROR


if __name__ == "__main__":
    sys.exit(main())
