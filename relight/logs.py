"""Logging set-up for the workflow's scripts: one log file per job, plus the terminal."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

__all__ = ["configure"]


def configure(log_path: str | Path | None, level: int = logging.INFO) -> logging.Logger:
    """Send ``relight`` log records to ``log_path`` (created) and to stderr.

    Returns the ``relight`` logger.
    """
    logger = logging.getLogger("relight")
    logger.setLevel(level)
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S")
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if log_path:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(log_path, mode="w"))
    for handler in handlers:
        handler.setFormatter(fmt)
        logger.addHandler(handler)
    logger.propagate = False
    return logger
