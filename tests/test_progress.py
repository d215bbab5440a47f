"""Progress bars show at a terminal only, and redraw at most once a second."""

from __future__ import annotations

import io

from jaxguard import progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_quiet_when_the_stream_is_not_a_terminal():
    out = io.StringIO()
    bar = progress.bar(100, desc="x", stream=out)
    assert bar.disable
    for _ in range(100):
        bar.update(1)
    bar.close()
    assert out.getvalue() == ""


def test_shown_on_a_terminal_unless_disabled():
    tty = _Tty()
    bar = progress.bar(10, desc="episodes", stream=tty)
    assert not bar.disable
    bar.update(10)
    bar.close()
    assert "episodes" in tty.getvalue()
    assert progress.bar(10, stream=_Tty(), enabled=False).disable


def test_redraws_at_most_once_a_second():
    tty = _Tty()
    bar = progress.bar(10_000, stream=tty)
    assert bar.mininterval == progress.MIN_INTERVAL_S >= 1.0
    for _ in range(10_000):  # a fast loop: far under a second
        bar.update(1)
    bar.close()
    assert tty.getvalue().count("\r") < 10
