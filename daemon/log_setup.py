"""The daemon's logging: one line per event on stderr, plain for journald or JSON lines for log shippers."""

from __future__ import annotations

import json
import logging
import sys

from daemon.log_limit import RepeatFilter


class _JsonFormatter(logging.Formatter):
    """One JSON object per line (for log shippers)."""

    def format(self, record: logging.LogRecord) -> str:
        return json.dumps({"time": round(record.created, 3), "level": record.levelname.lower(),
                           "logger": record.name, "message": record.getMessage()})


def setup_logging(json_lines: bool, level: str) -> None:
    """One line per event on stderr: plain for journald (which stamps time itself), or JSON; a message that
    repeats is written at most once a second, with how many were suppressed."""
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(RepeatFilter(period_s=1.0))
    handler.setFormatter(_JsonFormatter() if json_lines else logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=getattr(logging, level.upper()), handlers=[handler], force=True)
