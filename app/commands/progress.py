"""Progress bars for steps that take over a second (volume loading, meshing, long runs).

Pure modules (`mri/`, `tracking/`) never print: they accept an optional `progress` callback
`(fraction: float) -> None` (0..1). The app turns that into a tqdm bar on stderr.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from tqdm import tqdm

ProgressFn = Callable[[float], None]


@contextmanager
def progress_bar(description: str, *, enabled: bool = True) -> Iterator[ProgressFn]:
    """A context giving a `progress(fraction)` callback drawn as a bar on stderr (0..1 -> 0..100%)."""
    bar = tqdm(
        total=100,
        desc=description,
        unit="%",
        file=sys.stderr,
        disable=not enabled,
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
        yield update
        update(1.0)
    finally:
        bar.close()
