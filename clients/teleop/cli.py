"""``homer teleop``: teleoperate the simulated robot from TidyBot++'s phone page (or a keyboard or
gamepad in the same page) and record every episode between Start and End into a dataset."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from homer.clients.teleop.config import TeleopConfig

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args

POLL_S = 0.5


def teleop(config: TeleopConfig) -> int:
    """Serve until Ctrl-C or SIGTERM; 0 on a clean stop, 1 if the control loop failed, 2 on bad options."""
    # The teleop extra (python-socketio, aiohttp) and the simulator load only when the command runs.
    from homer.clients.teleop.app import TeleopApp

    try:
        app = TeleopApp(config)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        app.start()
    except OSError as exc:
        print(f"error: cannot serve on {config.host}:{config.port}: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"homer teleop: {config.task} ({config.control}), recording into {config.out}")
    for url in app.urls():
        local = "//localhost:" in url or "//127.0.0.1:" in url
        print(f"  open {url}" + ("" if local else "   (a phone or another computer on the same network)"))
    if config.https:
        print(f"  the certificate is self-signed ({config.tls_dir}): accept it once in the browser")
    print("Ctrl-C stops (an episode without End episode is discarded).")
    try:
        while not stop.wait(POLL_S) and not app.failed.is_set():
            pass
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        app.stop()
    counts = app.session.counts
    print(
        f"recorded {counts.episodes_recorded} episodes ({counts.episodes_discarded} discarded); messages: "
        f"{counts.accepted} accepted, {counts.stale} stale, {counts.malformed} malformed"
    )
    return 1 if app.failed.is_set() else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "teleop",
        help="teleoperate the simulator or the robot from TidyBot++'s phone app (or keyboard, mouse, gamepad); record demonstrations",
        description="Serve TidyBot++'s phone teleoperation page (WebXR over Socket.IO, with keyboard, mouse and gamepad "
        "fallbacks) and drive the simulated robot (or, with --robot tidybot, the robot) at 10 Hz; every episode between Start episode and End "
        "episode is recorded into the dataset.",
        usage="%(prog)s --task TASK --out DIR [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, TeleopConfig)
    parser.set_defaults(func=lambda args: teleop(config_from_args(TeleopConfig, args)))
