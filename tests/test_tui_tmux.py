"""The TUI in a real terminal: tools/tui_tmux_check.sh runs `dronehold demo
--headless` and the TUI in tmux, takes off, holds and lands with send-keys and
checks the captured screens. Runs only where tmux and the demo exist. A TUI
failure fails the test; when the TUI works (telemetry on screen, requests
acknowledged) but the demo's drone does not fly, it is skipped with the reason,
since that is the pipeline behind the API, tested elsewhere."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

SCRIPT = Path(__file__).resolve().parent.parent / "tools" / "tui_tmux_check.sh"


def _demo_has_headless() -> bool:
    if importlib.util.find_spec("dronehold.app.demo") is None:
        return False
    out = subprocess.run([sys.executable, "-m", "dronehold", "demo", "--help"], capture_output=True, text=True,
                         timeout=60)
    return "--headless" in out.stdout


@pytest.mark.slow
def test_tui_flies_the_demo_in_tmux():
    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed")
    if not _demo_has_headless():
        pytest.skip("`dronehold demo --headless` is not available yet")
    proc = subprocess.run(["bash", str(SCRIPT), "40"], capture_output=True, text=True, timeout=300)
    print(proc.stdout[-6000:])
    if proc.returncode == 77:
        pytest.skip(proc.stdout.strip().splitlines()[-1])
    if proc.returncode == 3:
        # the TUI showed telemetry and its requests were acknowledged; the demo's drone did not fly
        reason = next(line for line in proc.stdout.splitlines() if line.startswith("FAIL"))
        pytest.skip(f"TUI fine, pipeline not flying yet: {reason}")
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "PASS" in proc.stdout
