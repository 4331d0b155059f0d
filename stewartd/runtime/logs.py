"""The daemon's log: structlog events, JSON on stderr (the journal's), readable on a terminal.
The daemon's process and its front-end process log the same way."""

from __future__ import annotations

import sys


def configure_logging() -> None:
    import structlog

    tty = sys.stderr.isatty()
    renderer = structlog.dev.ConsoleRenderer() if tty else structlog.processors.JSONRenderer()
    # tracebacks (an internal error's) rendered into the event, never to the client
    tracebacks = [] if tty else [structlog.processors.format_exc_info]
    structlog.configure(processors=[structlog.processors.add_log_level,
                                    structlog.processors.TimeStamper(fmt="iso"), *tracebacks,
                                    renderer],
                        logger_factory=structlog.PrintLoggerFactory(file=sys.stderr))
