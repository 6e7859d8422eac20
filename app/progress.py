"""Progress of a long command: a live bar on a terminal, plain periodic lines anywhere else.

Off a terminal (CI logs, `| tee`, cron mail) tqdm's bar is a stream of carriage returns that shows as one
enormous line; there a line is printed every `PLAIN_INTERVAL_S` seconds and once at the end, each whole.
"""
from __future__ import annotations

import sys
from typing import IO, Any

from tqdm import tqdm

PLAIN_INTERVAL_S = 10.0  # seconds between two lines off a terminal
PLAIN_FORMAT = "{desc}: {n_fmt}/{total_fmt} {unit} ({percentage:.0f}%), {elapsed} elapsed"
PLAIN_FORMAT_NO_TOTAL = "{desc}: {n_fmt} {unit}, {elapsed} elapsed"


class _Discard:
    """tqdm's own writes (carriage returns, the closing newline) go nowhere; `PlainLines` writes its lines."""

    def write(self, _text: str) -> None:
        pass

    def flush(self) -> None:
        pass


class PlainLines(tqdm):
    """tqdm that writes each refresh as a line of its own, never a carriage return."""

    def __init__(self, *args: Any, out: IO[str], **kwargs: Any) -> None:
        self._out = out
        self._last_shown: int | None = None
        super().__init__(*args, file=_Discard(), **kwargs)

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        if msg is not None or self.n == self._last_shown:
            return True  # a clearing message, or close() right after the line of this count
        self._last_shown = self.n
        self._out.write(self.__str__().rstrip() + "\n")
        self._out.flush()
        return True


def is_terminal(stream: IO[str]) -> bool:
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


def progress(iterable: Any = None, *, desc: str, total: int | None = None, unit: str = "it",
             file: IO[str] | None = None, enabled: bool = True, leave: bool = True) -> tqdm:
    """A progress bar over `iterable` (or updated by hand): tqdm on a terminal, `PlainLines` elsewhere."""
    stream = file if file is not None else sys.stderr
    if is_terminal(stream):
        return tqdm(iterable, desc=desc, total=total, unit=unit, file=stream, disable=not enabled, leave=leave)
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    return PlainLines(iterable, desc=desc, total=total, unit=unit, out=stream, disable=not enabled,
                      mininterval=PLAIN_INTERVAL_S, maxinterval=PLAIN_INTERVAL_S, miniters=1, leave=True,
                      bar_format=PLAIN_FORMAT if total else PLAIN_FORMAT_NO_TOTAL)
