"""Snapshot of the whole TUI screen as text at 80x24 (an SSH terminal) and
160x48, under fixed telemetry (`fake.sample_telemetry`, 10 Hz on a fake clock),
a 2000-point map summary (`fake.sample_map_view`) and one daemon event, in the
camera layout and the two map layouts (key M). The expected screens are committed in tests/snapshots/;
after an intended change, regenerate them with

    DRONEHOLD_UPDATE_SNAPSHOTS=1 python3 -m pytest -q tests/test_tui_snapshot.py

and review the diff. (pytest-textual-snapshot is not used: it caps pytest < 9.)"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from dronehold import config
from dronehold.messages import Event
from dronehold.tui.app import OperatorApp, screen_text
from dronehold.tui.fake import FakeClient, sample_map_view, sample_telemetry

SNAPSHOTS = Path(__file__).parent / "snapshots"
UPDATE = os.environ.get("DRONEHOLD_UPDATE_SNAPSHOTS") == "1"


async def _screen(size: tuple[int, int], disconnected: bool = False, layout: str = "camera") -> str:
    clock = [500.0]
    client = FakeClient()
    app = OperatorApp(config.Settings(), client=client, clock=lambda: clock[0], tick_s=None)
    async with app.run_test(size=size) as pilot:
        app.handle_message(sample_map_view(2000, 4.9))
        if layout != "camera":
            app.set_map_layout(layout)
        for step in range(50, 61):
            clock[0] += 0.1
            app.handle_message(sample_telemetry(step))
        app.handle_message(Event(t=5.5, source="controller", kind="failsafe", name="vision_lost",
                                 text="coasting on the filter", severity="warning"))
        if disconnected:
            clock[0] += 2.5
            app.tick()
        await pilot.pause()
        await pilot.pause()
        return screen_text(app)


@pytest.mark.parametrize("size,name,layout", [((80, 24), "tui_80x24", "camera"), ((160, 48), "tui_160x48", "camera"),
                                              ((80, 24), "tui_80x24_disconnected", "camera"),
                                              ((80, 24), "tui_80x24_map", "map"), ((160, 48), "tui_160x48_split", "split")])
async def test_screen_matches_snapshot(size, name, layout):
    text = await _screen(size, disconnected=name.endswith("disconnected"), layout=layout)
    lines = text.rstrip("\n").split("\n")
    assert len(lines) == size[1] and max(len(line) for line in lines) <= size[0]
    path = SNAPSHOTS / f"{name}.txt"
    if UPDATE or not path.exists():
        path.write_text(text, encoding="utf-8")
        if not UPDATE:
            pytest.fail(f"{path} did not exist: written now, review and commit it")
    assert text == path.read_text(encoding="utf-8"), (
        f"screen differs from {path}; if intended, regenerate with DRONEHOLD_UPDATE_SNAPSHOTS=1")


@pytest.mark.parametrize("size", [(40, 12), (60, 20), (120, 30), (250, 70)])
async def test_other_terminal_sizes_draw_without_errors(size):
    text = await _screen(size)
    lines = text.rstrip("\n").split("\n")
    assert len(lines) == size[1] and max(len(line) for line in lines) <= size[0]
    assert "EMERGENCY" in lines[-1]               # the emergency key stays visible
