"""Where log records go: one stderr handler for a command's progress and diagnostics."""

from __future__ import annotations

import logging
import sys

# The root handler configure_logging installs, found by name: a second call replaces it and
# leaves every other handler (a test runner's) alone.
LOG_HANDLER_NAME = "homer.stderr"


class _StderrHandler(logging.StreamHandler):
    """A stream handler on whatever ``sys.stderr`` is when a record is written (a test's capture too)."""

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr  # under the handler's lock, as emit always is
        super().emit(record)


def configure_logging(level: int | str = logging.INFO, fmt: str = "%(message)s") -> None:
    """Send log records of ``level`` and above to stderr as ``fmt``: progress and diagnostics of a command.

    Called by ``homer.cli.main`` before a command runs; a server calls it again with its own level and
    format. Each call replaces the handler the previous one installed and leaves others alone.
    """
    root = logging.getLogger()
    for handler in [h for h in root.handlers if h.get_name() == LOG_HANDLER_NAME]:
        root.removeHandler(handler)
    handler = _StderrHandler()
    handler.set_name(LOG_HANDLER_NAME)
    handler.setFormatter(logging.Formatter(fmt))
    root.addHandler(handler)
    root.setLevel(level)
