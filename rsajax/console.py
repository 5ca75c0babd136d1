"""The commands' console: where the library's log messages go when a command runs.

Library modules log (`logging.getLogger(__name__)`, under "rsajax"); the commands
(`python -m rsajax.<verb>`) call `to_console()` first, which prints INFO messages to
stdout and warnings and errors to stderr, each as its bare text, as the commands always
printed them. Used as a library, rsajax stays quiet below WARNING unless the caller
configures logging.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["to_console"]


class _Console(logging.Handler):
    """INFO to stdout, WARNING and above to stderr; the streams are looked up at every
    message, so a redirected sys.stdout (pytest's capsys) is the one written to."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            stream = sys.stderr if record.levelno >= logging.WARNING else sys.stdout
            stream.write(self.format(record) + "\n")
            stream.flush()
        except Exception:  # noqa: BLE001 - logging must never raise into the caller
            self.handleError(record)


def to_console() -> None:
    """Print the library's messages of level INFO and above (idempotent)."""
    logger = logging.getLogger("rsajax")
    if not any(isinstance(h, _Console) for h in logger.handlers):
        logger.addHandler(_Console())
    logger.setLevel(logging.INFO)
    logger.propagate = False
