"""``homer annotate DATASET``: serve the annotation tool in the browser (viser) until Ctrl-C."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from homer.clients.annotate.session import AnnotationSession

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.data.store import DatasetError


@dataclass(frozen=True)
class AnnotateToolConfig:
    """Which dataset ``homer annotate`` opens, and where it serves the page."""

    dataset: Path = field(metadata=option(positional=True, metavar="DATASET"))
    """dataset store directory (homer collect, homer teleop)"""
    port: int = 8080
    """port of the page"""
    host: str = "127.0.0.1"
    """address to bind: 127.0.0.1 serves this machine only, 0.0.0.0 every network"""


def run(config: AnnotateToolConfig) -> int:
    """Serve the tool; 0 after Ctrl-C, 2 on a dataset that cannot be opened."""
    try:
        session = AnnotationSession(config.dataset)
    except (FileNotFoundError, DatasetError) as exc:
        print(f"homer annotate: {exc}", file=sys.stderr)
        return 2
    # viser, the annotate extra: `homer --help` and the other commands run without it.
    from homer.clients.annotate.gui import serve

    server = serve(session, config.host, config.port)
    print(f"homer annotate: {session.progress().text()}; open http://{config.host}:{server.get_port()}", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        unsaved = sorted(session.unsaved)
        if unsaved:
            print(f"homer annotate: stopped with unsaved changes in {', '.join(unsaved)}", file=sys.stderr)
    finally:
        server.stop()
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "annotate",
        help="mark keypose/dense segments and click salient points in the browser (new annotation version)",
        description="Open a dataset in a browser tool: scrub each episode's camera views, mark its keypose "
        "(arm or base) and dense segments, click each keypose's salient point in the point cloud, and save "
        "the labels as the episode's next annotation version (the recording stays as it was).",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, AnnotateToolConfig)
    parser.set_defaults(func=lambda args: run(config_from_args(AnnotateToolConfig, args)))
