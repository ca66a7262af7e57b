"""A regular install runs: build the wheel, install it into a fresh venv and fly
`dronehold demo --headless --seconds 5` from a folder that is not the checkout,
with the state directory systemd would give the service; then start the systemd
unit's own ExecStart line against the venv's `dronehold`.

Fast and offline: the wheel is built with the installed build backend
(`--no-build-isolation`, the `[test]` extras bring setuptools and wheel), the
venv sees the system's site-packages for the dependencies (`--no-deps`,
`--no-index`), and the test checks that the venv's `dronehold` is the wheel's,
not the editable checkout. The source is copied first so that no `build/` folder
of an earlier build can leak stale modules into the wheel."""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SOURCES = ("pyproject.toml", "README.md", "dronehold", "etc")


def _backend_missing() -> str | None:
    try:
        major = int(importlib.metadata.version("setuptools").split(".")[0])
        importlib.metadata.version("wheel")
    except importlib.metadata.PackageNotFoundError as exc:
        return f"{exc.name} is not installed"
    return None if major >= 68 else f"setuptools {importlib.metadata.version('setuptools')} < 68"


def _run(cmd: list, cwd: Path, env: dict, timeout: float) -> subprocess.CompletedProcess:
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} -> {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.mark.slow
def test_wheel_installs_and_flies_from_anywhere(tmp_path):
    missing = _backend_missing()
    if missing:
        # CI installs the [test] extras, so there a missing backend is a failure, not a skip
        (pytest.fail if os.environ.get("CI") else pytest.skip)(
            f"the wheel is built offline with the installed backend: {missing} (pip install -e '.[test]')")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    src, dist, venv, work = (tmp_path / d for d in ("src", "dist", "venv", "work"))
    for d in (src, work):
        d.mkdir()
    for name in SOURCES:
        s = REPO / name
        if s.is_dir():
            shutil.copytree(s, src / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(s, src / name)

    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index",
          "-w", dist, src], tmp_path, env, 300)
    (wheel,) = dist.glob("dronehold-*.whl")
    _run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", venv], tmp_path, env, 120)
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps", "--no-index",
          "--ignore-installed", wheel], tmp_path, env, 300)

    where = _run([python, "-c", "import dronehold, dronehold.config as c; "
                  "print(dronehold.__file__); print(c.DEFAULT_CONFIG); print(c.SCENES_DIR / 'room.toml')"],
                 work, env, 60).stdout.split()
    site = venv.resolve()
    for p in map(Path, where):
        assert p.resolve().is_relative_to(site), f"{p} is not the wheel's copy (editable checkout leaking in?)"
        assert p.is_file() and not p.is_symlink(), p

    exe = venv / "bin" / "dronehold"
    state = tmp_path / "state"                      # what systemd's StateDirectory= sets for the service
    flight = _run([exe, "demo", "--headless", "--seconds", "5", "--runtime-dir", tmp_path / "rt"],
                  work, {**env, "STATE_DIRECTORY": str(state)}, 180)
    assert "daemon up" in flight.stdout, flight.stdout
    assert any("link ok" in line for line in flight.stdout.splitlines()), flight.stdout
    assert list((state / "recordings").glob("*.mcap")), "the daemon recorded nothing under $STATE_DIRECTORY"
    assert not (work / "recordings").exists()

    # the service's own command line, with the configuration installed as the README says
    # (a copy of etc/dronehold.toml) and the directories systemd gives the unit
    installed = tmp_path / "etc-dronehold" / "dronehold.toml"
    installed.parent.mkdir()
    shutil.copy(REPO / "etc" / "dronehold.toml", installed)
    (exec_start,) = [ln.split("=", 1)[1] for ln in (REPO / "systemd" / "dronehold.service").read_text().splitlines()
                     if ln.startswith("ExecStart=")]
    argv = exec_start.replace("/usr/local/bin/dronehold", str(exe)).replace("/etc/dronehold/dronehold.toml",
                                                                          str(installed)).split()
    unit_env = {**env, "STATE_DIRECTORY": str(state), "RUNTIME_DIRECTORY": str(tmp_path / "unit-rt")}
    service = _run([*argv, "--seconds", "3"], work, unit_env, 120)
    assert "daemon up" in service.stdout + service.stderr, service.stdout + service.stderr
