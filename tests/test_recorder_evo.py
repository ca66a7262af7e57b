"""`dronehold log export` writes TUM files that `evo_ape` (the standard trajectory
evaluation tool) reads. evo is installed from PyPI when missing; without the
registry the test is skipped with the reason."""

import math
import shutil
import subprocess
import sys

import pytest

from dronehold import config, messages as m
from dronehold.recorder.logtool import export
from dronehold.recorder.mcapfile import RecordingWriter

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def _evo_ape() -> str:
    exe = shutil.which("evo_ape")
    if exe:
        return exe
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "evo"], capture_output=True, text=True, timeout=600)
    exe = shutil.which("evo_ape")
    if r.returncode != 0 or not exe:
        pytest.skip(f"evo not installable here (pip said: {r.stderr.strip()[-300:]})")
    return exe


@pytest.mark.slow
def test_exported_trajectories_evaluate_with_evo_ape(tmp_path):
    exe = _evo_ape()
    w = RecordingWriter(tmp_path / "f.mcap", config.Settings())
    for i in range(200):
        t = 10.0 + i * 0.05
        x, y = 0.5 * math.cos(0.3 * t), 0.5 * math.sin(0.3 * t)
        w.write(m.Truth(t=t, position_m=[x, y, 1.0], velocity_m_s=[0, 0, 0], yaw=0.3 * t))
        # the estimate: 2 cm off in x, the same yaw
        w.write(m.State(t=t, x=x + 0.02, y=y, z=1.0, yaw_deg=math.degrees(0.3 * t)))
    w.close()
    est, gt = tmp_path / "est.txt", tmp_path / "gt.txt"
    export(tmp_path / "f.mcap", tum=str(est), truth=str(gt))
    r = subprocess.run([exe, "tum", str(gt), str(est), "--no_warnings"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rmse = float(next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("rmse")).split()[-1])
    assert rmse == pytest.approx(0.02, abs=1e-3)       # without alignment: the 2 cm offset
    r = subprocess.run([exe, "tum", str(gt), str(est), "-a", "--no_warnings"], capture_output=True, text=True, timeout=120)
    rmse_aligned = float(next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("rmse")).split()[-1])
    assert rmse_aligned < 1e-3                          # SE(3) alignment removes a constant offset
