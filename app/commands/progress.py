"""Progress bars for steps that take over a second (volume loading, meshing, long runs).

Pure modules (`mri/`, `tracking/`) never print: they accept an optional `progress` callback
`(fraction: float) -> None` (0..1). The app turns that into a tqdm bar on stderr, but only when stderr is a
terminal: in a pipe, a log file or CI a bar is a trail of `\\r`-separated fragments (and a half-drawn one
would sit in front of the error line), so there nothing is written at all. Log records emitted while a bar
is up are printed above it (tqdm's logging redirect), not through it.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TextIO

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

ProgressFn = Callable[[float], None]


def is_terminal(stream: TextIO | None) -> bool:
    """True if `stream` is an open terminal (a closed or replaced stream without a tty counts as not)."""
    try:
        return bool(stream is not None and stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or closed
        return False


def _ignore(fraction: float) -> None:
    """The progress callback when no bar is drawn."""


@contextmanager
def progress_bar(
    description: str, *, enabled: bool = True, stream: TextIO | None = None
) -> Iterator[ProgressFn]:
    """A context giving a `progress(fraction)` callback drawn as a bar (0..1 -> 0..100%).

    Args:
        description: the bar's label.
        enabled: False draws nothing whatever the stream (e.g. `--no-progress`, `--json`).
        stream: where to draw; sys.stderr (looked up at entry) when None. Nothing is drawn unless it is a
            terminal. The bar is erased when the context exits, also on an exception, so an error line
            starts on a clean line.
    """
    stream = sys.stderr if stream is None else stream
    if not (enabled and is_terminal(stream)):
        yield _ignore
        return
    bar = tqdm(
        total=100,
        desc=description,
        unit="%",
        file=stream,
        leave=False,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}",
    )
    state = {"n": 0}

    def update(fraction: float) -> None:
        n = int(round(100 * min(max(fraction, 0.0), 1.0)))
        if n > state["n"]:
            bar.update(n - state["n"])
            state["n"] = n

    try:
        with logging_redirect_tqdm():
            yield update
            update(1.0)
    finally:
        bar.close()
