"""The long commands' progress (dronehold/progress.py): a bar redrawn in place
on a terminal, at most eleven plain lines otherwise, nothing when disabled."""

from __future__ import annotations

import io

from dronehold.progress import Progress


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_terminal_gets_one_bar_redrawn_in_place():
    out, clock = Tty(), [0.0]
    with Progress("replay", out, clock=lambda: clock[0]) as bar:
        for i in range(101):
            clock[0] += 0.0625              # exact in binary: a redraw every second update
            bar.update(i / 100, f"{i} s")
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n")
    frames = text.rstrip("\n").split("\r")[1:]
    assert 40 <= len(frames) <= 60                     # redrawn at most every 0.1 s, the last one always
    assert frames[-1].startswith("replay [" + "#" * 30 + "] 100.0% 100 s")


def test_plain_output_gets_a_line_every_tenth():
    out = io.StringIO()
    with Progress("vo", out) as bar:
        for i in range(1001):
            bar.update(i / 1000)
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 11
    assert lines[0] == "vo:   0%" and lines[-1] == "vo: 100%"


def test_disabled_writes_nothing():
    out = Tty()
    with Progress("bench", out, enabled=False) as bar:
        bar.update(0.5)
    assert out.getvalue() == ""
