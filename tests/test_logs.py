"""Where a command's log records go (homer.logs)."""

from __future__ import annotations

import logging

from homer.logs import LOG_HANDLER_NAME, configure_logging


def test_records_reach_the_stderr_of_the_moment_and_a_second_call_replaces_the_handler(capsys) -> None:
    root = logging.getLogger()
    others = [h for h in root.handlers if h.get_name() != LOG_HANDLER_NAME]
    level = root.level
    try:
        configure_logging()
        configure_logging(logging.WARNING, fmt="%(levelname)s %(name)s: %(message)s")
        assert [h.get_name() for h in root.handlers].count(LOG_HANDLER_NAME) == 1
        assert [h for h in root.handlers if h.get_name() != LOG_HANDLER_NAME] == others
        logging.getLogger("homer.test").info("not shown")
        logging.getLogger("homer.test").warning("shown once")
        assert capsys.readouterr().err == "WARNING homer.test: shown once\n"
    finally:
        for handler in [h for h in root.handlers if h.get_name() == LOG_HANDLER_NAME]:
            root.removeHandler(handler)
        root.setLevel(level)
