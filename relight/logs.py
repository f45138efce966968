"""Logging set-up for the workflow's scripts: one log file per job, plus the terminal.

:func:`configure` sends the ``relight`` loggers to the job's log file and to stderr.
:class:`Progress` and :func:`progress` report how far a long loop has got, at most every few
seconds, through those loggers: a line such as
``transport: 40960/545027 samples (7.5 %), 12 s elapsed, eta 2 min 29 s`` lands in the log
file and on the terminal (or in the SLURM job's output on a cluster). Setting the environment
variable ``RELIGHT_PROGRESS_BAR=1`` adds a tqdm bar on stderr when stderr is a terminal.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time
import traceback
from collections.abc import Callable, Generator, Iterable
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

__all__ = ["Progress", "configure", "format_duration", "progress"]

T = TypeVar("T")

#: Environment variable that turns the tqdm bar on ("1") where stderr is a terminal.
BAR_ENV = "RELIGHT_PROGRESS_BAR"


def configure(log_path: str | Path | None, level: int = logging.INFO) -> logging.Logger:
    """Send ``relight`` log records to ``log_path`` (created) and to stderr.

    Also installs an exception hook: an input error of the package (a ``ValueError`` subclass
    defined in ``relight``, e.g. an unreadable photo) that ends the script is reported as one
    ``ERROR`` line naming the file and what is wrong, with the traceback in the log file only;
    any other exception keeps Python's usual report.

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
    sys.excepthook = _report_error
    return logger


def _is_input_error(kind: type[BaseException]) -> bool:
    return issubclass(kind, ValueError) and kind.__module__.split(".")[0] == "relight"


def _report_error(
    kind: type[BaseException], error: BaseException, tb: TracebackType | None
) -> None:
    """``sys.excepthook``: one line for the package's input errors, the traceback to the log."""
    if not _is_input_error(kind):
        sys.__excepthook__(kind, error, tb)
        return
    logger = logging.getLogger("relight")
    logger.error("%s", error)
    text = "".join(traceback.format_exception(kind, error, tb))
    for handler in logger.handlers:
        if isinstance(handler, logging.FileHandler) and handler.stream is not None:
            handler.stream.write(text)
            handler.flush()


def format_duration(seconds: float) -> str:
    """A duration for people: ``0.4 s``, ``12 s``, ``4 min 05 s``, ``2 h 03 min``.

    Parameters
    ----------
    seconds : float
        Non-negative and finite; anything else gives ``"?"``.

    Returns
    -------
    str
    """
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    if seconds < 10:
        return f"{seconds:.1f} s"
    whole = round(seconds)
    if whole < 60:
        return f"{whole} s"
    if whole < 3600:
        return f"{whole // 60} min {whole % 60:02d} s"
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min"


def _want_bar(bar: bool | None) -> bool:
    if bar is not None:
        return bar
    if os.environ.get(BAR_ENV, "") != "1":
        return False
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty())


class Progress:
    """Count the items of a long loop and log how far it has got, at most every few seconds.

    Parameters
    ----------
    total : int or None
        Number of items expected; None when unknown (the lines then carry no percentage or
        eta).
    what : str
        What is counted, the start of each line (``"visibility"``).
    unit : str, optional
        Name of the items (``"vertices"``), printed after the count.
    every_seconds : float, optional
        Least time between two progress lines. The line for the last item (``count ==
        total``) and the closing line are always written.
    logger : logging.Logger, optional
        Where the lines go; the ``relight`` logger by default.
    level : int, optional
        Their level, INFO by default.
    clock : callable, optional
        Seconds from a monotonic clock; tests pass a fake one.
    bar : bool or None, optional
        Also show a tqdm bar on stderr. None (the default): only where stderr is a terminal and
        the environment has ``RELIGHT_PROGRESS_BAR=1``, so that parallel jobs and cluster logs
        get plain lines.

    Notes
    -----
    :meth:`advance` may be called from several threads. The eta assumes a constant rate:
    ``elapsed * (total - count) / count``. Use it as a context manager, or call
    :meth:`close`, so that a loop that stops early (or has no known total) still ends with a
    line.

    Examples
    --------
    >>> with Progress(len(chunks), "transport", unit="chunks") as bar:  # doctest: +SKIP
    ...     for chunk in chunks:
    ...         work(chunk)
    ...         bar.advance()
    """

    def __init__(
        self,
        total: int | None,
        what: str,
        *,
        unit: str = "",
        every_seconds: float = 5.0,
        logger: logging.Logger | None = None,
        level: int = logging.INFO,
        clock: Callable[[], float] = time.monotonic,
        bar: bool | None = None,
    ) -> None:
        if total is not None:
            if isinstance(total, bool) or not isinstance(total, int) or total < 0:
                raise ValueError(f"{total=} but expected a non-negative int or None")
        if not (isinstance(every_seconds, (int, float)) and every_seconds >= 0):
            raise ValueError(f"{every_seconds=} but expected a number >= 0")
        self.total = total
        self.what = what
        self.unit = f" {unit}" if unit else ""
        self.every_seconds = float(every_seconds)
        self.logger = logger if logger is not None else logging.getLogger("relight")
        self.level = level
        self.clock = clock
        self.count = 0
        self.lines = 0
        self.start = clock()
        self._last = self.start
        self._finished = False
        self._lock = threading.Lock()
        self._bar: Any = None
        if _want_bar(bar):
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=what, unit=unit or "it", file=sys.stderr)

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def elapsed(self) -> float:
        """Seconds since the counter was made."""
        return self.clock() - self.start

    def eta(self) -> float | None:
        """Seconds still to go at the rate so far; None when it cannot be told."""
        if self.total is None or self.count <= 0:
            return None
        remaining = max(self.total - self.count, 0)
        return self.elapsed * remaining / self.count

    def advance(self, n: int = 1, detail: str = "") -> None:
        """Count ``n`` more items done; log a line if ``every_seconds`` have passed.

        ``detail`` (the item just done, say) ends the line if one is written.
        """
        with self._lock:
            self.count += n
            if self._bar is not None:
                self._bar.update(n)
            now = self.clock()
            done = self.total is not None and self.count >= self.total
            if done and not self._finished:
                self._finished = True
                self._write(self._done_line(), detail)
            elif not done and now - self._last >= self.every_seconds:
                self._last = now
                self._write(self._progress_line(), detail)

    def close(self) -> None:
        """End the count: log the closing line unless the last item already did."""
        with self._lock:
            if not self._finished:
                self._finished = True
                self._write(self._done_line())
            if self._bar is not None:
                self._bar.close()
                self._bar = None

    # -- lines --------------------------------------------------------------------------------

    def _count_text(self) -> str:
        if self.total is None:
            return f"{self.count}{self.unit}"
        return f"{self.count}/{self.total}{self.unit}"

    def _percent(self) -> str:
        if self.total is None:
            return ""
        share = 100.0 if self.total == 0 else 100.0 * self.count / self.total
        return f" ({share:.1f} %)"

    def _progress_line(self) -> str:
        line = f"{self.what}: {self._count_text()}{self._percent()}, "
        line += f"{format_duration(self.elapsed)} elapsed"
        eta = self.eta()
        if eta is not None:
            line += f", eta {format_duration(eta)}"
        return line

    def _done_line(self) -> str:
        stopped = self.total is not None and self.count < self.total
        verb = "stopped after" if stopped else "done in"
        elapsed = format_duration(self.elapsed)
        return f"{self.what}: {self._count_text()}{self._percent()} {verb} {elapsed}"

    def _write(self, line: str, detail: str = "") -> None:
        self.lines += 1
        self.logger.log(self.level, "%s%s", line, f" ({detail})" if detail else "")


def progress(
    iterable: Iterable[T],
    total: int | None = None,
    what: str = "progress",
    *,
    unit: str = "",
    every_seconds: float = 5.0,
    logger: logging.Logger | None = None,
    clock: Callable[[], float] = time.monotonic,
    bar: bool | None = None,
) -> Generator[T, None, None]:
    """Yield the items of ``iterable``, logging progress as :class:`Progress` does.

    An item counts as done when the loop asks for the next one.

    Parameters
    ----------
    iterable : iterable
    total : int, optional
        Number of items; ``len(iterable)`` when omitted and it has one, else unknown (a
        generator).
    what, unit, every_seconds, logger, clock, bar
        As for :class:`Progress`.

    Yields
    ------
    The items of ``iterable``.
    """
    if total is None:
        try:
            total = len(iterable)  # type: ignore[arg-type]
        except TypeError:
            total = None
    with Progress(
        total,
        what,
        unit=unit,
        every_seconds=every_seconds,
        logger=logger,
        clock=clock,
        bar=bar,
    ) as counter:
        for item in iterable:
            yield item
            counter.advance()
