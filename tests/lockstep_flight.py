"""A lockstep flight up to a tracking map, for the tests that then do something to it
(an occlusion, a stage restart): the scene without its disturbances, take-off, and
the map initialisation of the reference thesis (Škoda 2014): keyframe, ~10 cm
sideways, keyframe, retried alternating right and left."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from dronehold.config import SCENES_DIR, Settings
from dronehold.messages import PredictedState


def run_until(rt, t: float, cond: Callable[[], bool] | None = None) -> bool:
    """Run the lockstep runtime to time t, stopping early (True) once cond holds."""
    while rt.now < t - 1e-9:
        rt.run_until(min(t, rt.now + 0.02))
        if cond is not None and cond():
            return True
    return cond() if cond is not None else True


def calm_flight(settings: Settings, scene: str, seed: int = 1):
    """(runtime, simulated drone) of `scene` (a shipped scene's name) without its disturbances."""
    from dronehold.runtime.lockstep import Lockstep
    from dronehold.sim.core import SimDrone
    from dronehold.sim.scene import Scene

    sc = Scene.load(Path(SCENES_DIR) / f"{scene}.toml")
    sc.disturbances = []
    drone = SimDrone(sc, settings, seed, video=True)
    return Lockstep(settings, drone, None), drone


def take_off_and_map(rt, predicted: Callable[[], PredictedState | None]) -> None:
    """Take off, climb-settle, initialise the map until the filter's vision is good
    (`predicted` gives the newest PredictedState the test's tap saw)."""
    ctl = rt.stage("controller").core

    def tracking() -> bool:
        p = predicted()
        return p is not None and p.vision == "good"

    rt.run_until(rt.now + 0.5)
    rt.request("takeoff")
    assert run_until(rt, rt.now + 10.0, lambda: ctl.flying), "the drone did not take off"
    run_until(rt, rt.now + 2.0)
    for attempt in range(3):
        p = predicted()
        rt.request("init_map")
        rt.request("goto", x=p.x + (0.1 if attempt % 2 == 0 else -0.1), y=p.y, z=p.z, yaw_deg=p.yaw_deg)
        if run_until(rt, rt.now + 5.0, tracking):
            break
        rt.request("keyframe")
        if run_until(rt, rt.now + 4.0, tracking):
            break
    assert tracking(), "the map never started tracking"
