"""Logging set-up shared by every dronehold process.

On a terminal: `time LEVEL [process] logger: message`. Under systemd (stderr
connected to the journal, `JOURNAL_STREAM` set): no timestamp (journald adds
one) and a `<N>` syslog priority prefix per line, so `journalctl -p warning`
filters by severity and each stage's lines carry its name.
"""

from __future__ import annotations

import logging
import os
import sys

_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


class _JournalFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        prio = _PRIORITY.get(record.levelno, 6)
        return "\n".join(f"<{prio}>{line}" for line in super().format(record).splitlines())


def under_journal() -> bool:
    """stderr goes to journald (systemd sets JOURNAL_STREAM to its device:inode)."""
    js = os.environ.get("JOURNAL_STREAM", "")
    if not js or ":" not in js:
        return False
    try:
        st = os.fstat(sys.stderr.fileno())
    except (OSError, ValueError):
        return False
    return js == f"{st.st_dev}:{st.st_ino}"


def setup(process: str = "", level: int = logging.INFO) -> None:
    """Configure the root logger once per process (a no-op when already set up)."""
    root = logging.getLogger()
    if root.handlers:
        return
    tag = f"[{process}] " if process else ""
    handler = logging.StreamHandler(sys.stderr)
    if under_journal():
        handler.setFormatter(_JournalFormatter(f"{tag}%(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter(f"%(asctime)s %(levelname)s {tag}%(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(level)
