"""The daemon's log: structlog events, JSON on stderr (the journal's), readable on a terminal.
The daemon's process and its front-end process log the same way."""

from __future__ import annotations

import json
import sys
import time
from datetime import UTC, datetime


def configure_logging(ship=None) -> None:
    """``ship(event_dict) -> bool``, when given, takes an event to be written elsewhere (the
    daemon's loop hands its events to the front-end process, which renders and writes them:
    rendering and writing an event costs the loop's cold caches 200-350 us); an event it does
    not take (one with a traceback, or the front-end gone) is written here."""
    import structlog

    tty = sys.stderr.isatty()
    renderer = structlog.dev.ConsoleRenderer() if tty else structlog.processors.JSONRenderer()
    # tracebacks (an internal error's) rendered into the event, never to the client
    tracebacks = [] if tty else [structlog.processors.format_exc_info]
    shipping = [] if ship is None else [_Shipper(ship)]
    structlog.configure(processors=[structlog.processors.add_log_level, *shipping,
                                    structlog.processors.TimeStamper(fmt="iso"), *tracebacks,
                                    renderer],
                        logger_factory=structlog.PrintLoggerFactory(file=sys.stderr))


class _Shipper:
    def __init__(self, ship):
        self.ship = ship

    def __call__(self, logger, method, event_dict):
        import structlog

        if "exc_info" not in event_dict:
            event_dict["_t"] = time.time()
            if self.ship(event_dict):
                raise structlog.DropEvent
            del event_dict["_t"]
        return event_dict


def write_shipped(event_dict: dict, stream=None) -> None:
    """Write an event another process shipped (``configure_logging(ship=...)``) as that
    process would have: JSON with its level and its own time."""
    stream = stream or sys.stderr
    t = event_dict.pop("_t", None)
    stamp = (datetime.fromtimestamp(t, UTC).isoformat().replace("+00:00", "Z")
             if isinstance(t, float) else None)
    event_dict["timestamp"] = stamp
    try:
        line = json.dumps(event_dict, default=str)
    except (TypeError, ValueError):
        line = json.dumps({"event": str(event_dict.get("event")), "level": "error",
                           "timestamp": stamp, "note": "an event that could not be written"})
    print(line, file=stream, flush=True)
