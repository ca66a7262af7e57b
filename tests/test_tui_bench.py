"""The TUI frame-rate benchmark runs and prints its figures (no timing
assertion): a short 10 Hz feed must be processed completely."""

from __future__ import annotations

import asyncio

from dronehold.bench import tui as bench
import pytest

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def test_bench_prints_frame_rate(capsys):
    assert bench.main(["--seconds", "1", "--rates", "10", "--size", "80x24"]) == 0
    out = capsys.readouterr().out
    print(out)
    assert "feed  10.0 Hz: " in out and "frames for" in out and "fps" in out and "per frame" in out


def test_ten_hz_feed_is_fully_processed():
    r = asyncio.run(bench.measure(10.0, 1.0, (80, 24)))
    assert r["taken"] == r["fed"] == 10 and r["backlog"] == 0 and r["view_updates"] == r["fed"]


def test_map_layout_feed_is_fully_processed_with_the_whole_map_shown():
    r = asyncio.run(bench.measure(10.0, 1.0, (80, 24), layout="map", map_points=2000))
    assert r["fed"] == 10 and r["taken"] == 12 and r["backlog"] == 0 and r["map_shown"] == 2000
    assert r["map_fps"] > 0
