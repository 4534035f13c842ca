"""A run folder's logs: one line format for every process of a run, and the records of a block into a file.

Every process of a run writes its log in `LOG_FORMAT` (the services through `configure_logging`, a serial run and
the launcher through `record_logs`), so logs/ reads alike whichever way the run ran.
"""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterator
from pathlib import Path

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s[%(process)d]: %(message)s"
SERIAL_LOG = "serial.log"
"""A serial run's log, in its folder's logs/."""
LAUNCHER_LOG = "launcher.log"
"""The launcher's own log beside its services' (curriculum.log, learner.log, actors.log)."""


def configure_logging(level: str) -> None:
    """A service process's logging: its records at `level` and above, in `LOG_FORMAT`, to stderr (which its
    launcher sends to the service's log file)."""
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format=LOG_FORMAT)


@contextlib.contextmanager
def record_logs(file: Path, level: int = logging.INFO) -> Iterator[None]:
    """While the block runs, every `dcrl.*` logger's records at `level` and above are appended to `file`.

    The `dcrl` logger is let down to `level` for the block (then set back), or its INFO records would never be made.
    Where nothing handles dcrl's records otherwise (a command line, no logging configured), its warnings also go
    to stderr, as Python's last-resort handler sent them before this file handler took its place.
    """
    file.parent.mkdir(parents=True, exist_ok=True)
    logger = logging.getLogger("dcrl")
    handlers: list[logging.Handler] = [logging.FileHandler(file, encoding="utf-8")]
    handlers[0].setLevel(level)
    handlers[0].setFormatter(logging.Formatter(LOG_FORMAT))
    if not logger.hasHandlers():
        handlers.append(logging.StreamHandler(sys.stderr))
        handlers[1].setLevel(logging.WARNING)
    previous_level = logger.level
    if logger.getEffectiveLevel() > level:
        logger.setLevel(level)
    for handler in handlers:
        logger.addHandler(handler)
    try:
        yield
    finally:
        for handler in handlers:
            logger.removeHandler(handler)
            handler.close()
        logger.setLevel(previous_level)
