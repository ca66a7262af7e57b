"""The shipped systemd units pass `systemd-analyze verify` (CI installs Debian's
systemd package when the tool is missing; without it the test skips with a reason)."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

UNITS = Path(__file__).resolve().parent.parent / "systemd"


def _verify(unit: Path, tmp_path: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("dronehold")
    if exe is None:
        pytest.skip("the dronehold console script is not installed (pip install -e .)")
    # verify checks that ExecStart exists: point it at this machine's installed script
    text = unit.read_text().replace("/usr/local/bin/dronehold", exe)
    copy = tmp_path / unit.name
    copy.write_text(text)
    return subprocess.run(["systemd-analyze", "verify", "--man=no", str(copy)],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("name", ["dronehold.service", "dronehold-sim.service"])
def test_units_verify(name, tmp_path):
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not available (apt-get install systemd)")
    r = _verify(UNITS / name, tmp_path)
    # the only tolerated complaints are about the host (no dronehold user here, no running systemd)
    problems = [ln for ln in (r.stdout + r.stderr).splitlines()
                if ln.strip() and not re.search(r"user|group|Failed to connect|System has not been booted|bus", ln, re.I)]
    assert r.returncode == 0 or not problems, r.stdout + r.stderr
    assert not problems, "\n".join(problems)


def test_service_has_the_required_settings():
    text = (UNITS / "dronehold.service").read_text()
    for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "KillMode=mixed", "User=dronehold",
                "StateDirectory=", "LogsDirectory=", "RuntimeDirectory=", "ConfigurationDirectory=",
                "ProtectSystem=strict", "NoNewPrivileges=yes", "PrivateTmp=yes", "RestrictAddressFamilies=",
                "SystemCallFilter="):
        assert key in text, key
    # StartLimitIntervalSec belongs in [Unit] (gotchas)
    unit_part = text.split("[Service]")[0]
    assert "StartLimitIntervalSec" in unit_part
