"""Shared fixtures: where the real AR.Drone 2 captures are, and default settings."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import pytest

from dronehold import config

REPO = Path(__file__).resolve().parent.parent


def _find_shared() -> Path:
    # CI puts shared/ beside the clone; developers have ../shared from the repo root.
    env = os.environ.get("DRONEHOLD_SHARED")
    candidates = [Path(env)] if env else []
    candidates += [REPO.parent / "shared", REPO.parent.parent / "shared", Path("/work/shared")]
    for c in candidates:
        if (c / "data" / "ardrone2").is_dir():
            return c
    raise RuntimeError("cannot find ../shared/data/ardrone2 (set DRONEHOLD_SHARED)")


@pytest.fixture(scope="session")
def tum_fr1_rpy() -> Path:
    """TUM RGB-D fr1/rpy (grey JPEGs, calib.toml, times.txt, gt.tum); the test skips without it."""
    try:
        d = _find_shared() / "data" / "tum_fr1_rpy"
    except RuntimeError:
        d = None
    if d is None or not (d / "images").is_dir():
        pytest.skip("shared/data/tum_fr1_rpy is not beside the clone (set DRONEHOLD_SHARED)")
    return d


@pytest.fixture(scope="session")
def ardrone_data() -> Path:
    """Folder with the real captures navdata-full.bin and video-pave64.bin."""
    return _find_shared() / "data" / "ardrone2"


@pytest.fixture(scope="session")
def recorded_flight(tmp_path_factory):
    """A simulated flight (take off, the map initialisation of the reference thesis, 3 s HOLD) recorded
    in lockstep, once per run: the replay and the views tests share it (read only). Under xdist the
    workers share one copy (the first to get the lock records it)."""
    import fcntl
    import json

    from dronehold.bench.recorder import record_flight
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER") is not None:
        root = root.parent                       # the run's folder, above each worker's own
    folder = root / "recorded-flight"
    folder.mkdir(exist_ok=True)
    path, info = folder / "flight.mcap", folder / "flight.json"
    with open(folder / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not info.exists():
            rec = record_flight(config.Settings(), path, hold_s=3.0)
            info.write_text(json.dumps(rec))
        rec = json.loads(info.read_text())
    return path, rec


@pytest.fixture
def settings() -> config.Settings:
    return config.load(config.DEFAULT_CONFIG)


@pytest.fixture(scope="session")
def room_renderer():
    """The room scene's renderer with the default camera (mapper tests render keyframes with it)."""
    from dronehold.camera import Camera
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    return Renderer(Scene.load(REPO / "etc" / "scenes" / "room.toml"), Camera.from_settings(config.Settings().camera))



# ------------------------------------------------------------------ two workers, one real-time lane
# The README's command runs the suite on two pytest-xdist workers. Tests marked `realtime` fly the process
# runtime against real sockets (fixed AR.Drone ports, a sim and a daemon that need most of a core to keep
# their 30 fps): they all run in one group, one after another, at normal priority, while the other worker
# runs the deterministic lockstep tests niced, so the real-time lane keeps the CPU it needs and its
# figures stay those of a quiet machine. Without xdist nothing changes.

_LOCKSTEP_NICE = 10
_AUTOGROUP = "/proc/self/autogroup"


def _own_autogroup() -> None:
    """With the kernel's autogroup scheduling (on in most distributions) CPU is shared between
    sessions first and a nice value counts only inside its session: `demo` starts the daemon and
    the sim in sessions of their own, so a niced worker in the terminal's session would still get
    as much CPU as the whole daemon. A worker in a session of its own, with that session's nice
    value set, weighs what its nice value says."""
    if os.path.exists(_AUTOGROUP) and os.getsid(0) != os.getpid():
        try:
            os.setsid()
        except OSError:               # already a process group leader: stay in the shared session
            pass


def _set_priority(nice: int) -> None:
    """This process's nice value and, when it leads its own session, that session's."""
    # lowering a nice value again needs root: without it the worker stays niced, still correct
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    if os.getsid(0) == os.getpid():
        with contextlib.suppress(OSError), open(_AUTOGROUP, "w") as f:
            f.write(str(nice))


@pytest.hookimpl(tryfirst=True)      # before xdist reads the group marks into the node ids
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("realtime") is not None:
            item.add_marker(pytest.mark.xdist_group("realtime"))


@pytest.fixture(autouse=True)
def _cpu_priority(request):
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        yield
        return
    _own_autogroup()
    _set_priority(0 if request.node.get_closest_marker("realtime") is not None else _LOCKSTEP_NICE)
    yield
