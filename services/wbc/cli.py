"""``homer wbc serve``: the whole-body controller as a gRPC service.

Prints ``serving homer.v1.WholeBodyController on HOST:PORT`` once it answers health checks
(``--port 0`` picks a free port; read it from that line) and stops cleanly on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

DEFAULT_PORT = 50051


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("wbc", help="the whole-body controller service")
    sub = parser.add_subparsers(dest="wbc_command", metavar="SUBCOMMAND")
    sub.required = True
    serve = sub.add_parser(
        "serve",
        help="serve homer.v1.WholeBodyController over gRPC",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from homer.services.server import add_server_arguments

    add_server_arguments(serve, default_port=DEFAULT_PORT)
    wbc = serve.add_argument_group("controller")
    wbc.add_argument(
        "--model",
        default="project",
        metavar="project|MJCF",
        help="robot model: 'project' (homer_wbc.robot_model.load_robot_model()) or the path of an MJCF "
        "file with the same joint names and pinch_site, e.g. $MENAGERIE_ROOT/stanford_tidybot/tidybot.xml "
        "(default: project)",
    )
    wbc.add_argument(
        "--solver", choices=("daqp", "clarabel"), default=None, help="QP solver (default: the controller's)"
    )
    wbc.add_argument(
        "--collision-avoidance",
        action="store_true",
        help="keep arm geoms away from the base geoms (slower solves)",
    )
    wbc.add_argument(
        "--max-target-distance-m",
        type=float,
        default=3.0,
        help="refuse targets farther than this from the base origin (default: %(default)g m)",
    )
    serve.set_defaults(func=run_serve)


def load_model(spec: str):  # -> mujoco.MjModel (mujoco imported lazily)
    """The project model for ``"project"``, else the MJCF at path ``spec``."""
    if spec == "project":
        from homer_wbc.robot_model import load_robot_model

        return load_robot_model()
    import mujoco

    path = pathlib.Path(os.path.expandvars(os.path.expanduser(spec)))
    if not path.is_file():
        raise FileNotFoundError(f"--model: no MJCF file at {path} (use 'project' or a path to an .xml)")
    return mujoco.MjModel.from_xml_path(str(path))


def run_serve(args: argparse.Namespace) -> int:
    from homer.services.server import build_server, serve_until_signalled, server_kwargs_from_args
    from homer.services.wbc.server import SERVICE_NAME, WholeBodyControllerServicer, add_to_server, controller_factory

    from homer_wbc.config import WbcConfig

    try:
        model = load_model(args.model)
    except (FileNotFoundError, ValueError) as exc:
        print(f"homer wbc serve: {exc}", file=sys.stderr)
        return 2
    overrides: dict[str, object] = {}
    if args.solver is not None:
        overrides["solver"] = args.solver
    if args.collision_avoidance:
        overrides["collision_avoidance"] = True
    config = WbcConfig(**overrides)
    try:
        servicer = WholeBodyControllerServicer(controller_factory(model, config), args.max_target_distance_m)
        running = build_server([add_to_server(servicer)], [SERVICE_NAME], **server_kwargs_from_args(args))
    except (ValueError, OSError) as exc:
        print(f"homer wbc serve: {exc}", file=sys.stderr)
        return 2
    return serve_until_signalled(running)
