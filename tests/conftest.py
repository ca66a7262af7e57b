"""Shared fixtures: where the real AR.Drone 2 captures are, and default settings."""

from __future__ import annotations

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
    in lockstep, once per session: the replay and the views tests share it (read only)."""
    from dronehold.bench.recorder import record_flight
    path = tmp_path_factory.mktemp("flight") / "flight.mcap"
    rec = record_flight(config.Settings(), path, hold_s=3.0)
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

