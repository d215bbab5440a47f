"""Progress bars that help at a terminal and stay out of logs.

A bar redrawn ten times a second and piped to a file writes megabytes of carriage returns, so a
bar is shown only when asked for AND the stream is a terminal, and it redraws at most once a
second.
"""

from __future__ import annotations

import sys

from tqdm.auto import tqdm

MIN_INTERVAL_S = 1.0


def bar(total: int | None = None, *, desc: str = "", unit: str = "it", enabled: bool = True,
        stream=None, **kwargs) -> tqdm:
    """A tqdm bar on ``stream`` (default stderr), disabled unless ``enabled`` and the stream is
    a terminal."""
    stream = sys.stderr if stream is None else stream
    show = bool(enabled) and hasattr(stream, "isatty") and stream.isatty()
    kwargs.setdefault("leave", False)
    return tqdm(total=total, desc=desc, unit=unit, disable=not show, file=stream,
                mininterval=MIN_INTERVAL_S, **kwargs)
