"""Logging to stderr in journald's priority format: each line starts with `<N>` (sd-daemon(3)).

systemd reads the prefix (SyslogLevelPrefix=yes, the default) and files the line at priority N:
3 err, 4 warning, 5 notice, 6 info, 7 debug. Outside systemd the prefix stays readable.
Not for the real-time cycle: formatting and writing text happens only in non-RT code paths.
"""

from __future__ import annotations

import logging
import sys

_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}
NOTICE = 25  # between INFO and WARNING, like syslog's notice
logging.addLevelName(NOTICE, "NOTICE")
_PRIORITY[NOTICE] = 5


def priority(levelno: int) -> int:
    """syslog priority for a logging level (nearest level at or below it)."""
    best = 7
    for level, prio in sorted(_PRIORITY.items()):
        if levelno >= level:
            best = prio
    return best


class JournalFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        prefix = f"<{priority(record.levelno)}>"
        return "\n".join(prefix + line for line in text.splitlines() or [""])


def setup(name: str = "rtcontrol", level: int = logging.INFO, stream=None) -> logging.Logger:  # noqa: ANN001
    """The project logger writing `<N>[process] message` lines to stderr (idempotent)."""
    log = logging.getLogger(name)
    log.setLevel(level)
    for h in list(log.handlers):
        if getattr(h, "_rtcontrol_journal", False):
            log.removeHandler(h)
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JournalFormatter("%(name)s: %(message)s"))
    handler._rtcontrol_journal = True  # type: ignore[attr-defined]
    log.addHandler(handler)
    log.propagate = False
    return log
