"""Restart as resume in the process runtime (docs/restart.md): one mapped room
HOLD (`dronehold sim` + `dronehold daemon`, DemoStack) in which the five pipeline
stages are SIGKILLed one after another (`tools/long_hold.py`'s Killer, as
`--kill-every` does). After each kill, measured against the simulator's truth:
the stage said it resumed, the flight came back to HOLD with the filter's vision
good and no failsafe, on the same hold point, the estimate's offset from the
truth did not jump (no re-anchoring), and the true deviation stayed within the
issue's bound; over the whole HOLD the true RMS stays within its bound and the
mission ends in HOLD.

Robust to a slow machine: every wait is for an event with a generous cap, and
the time to recover is printed, never asserted (a loaded 2-core box adds
seconds to a process start that a real companion computer does not).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from dronehold import config
from dronehold.app.demo import DemoStack, fly_mission

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

TOOL = Path(__file__).resolve().parents[1] / "tools" / "long_hold.py"
KILLED = ["tracker", "mapper", "ekf", "controller", "link"]
BETWEEN_S = 6.0              # HOLD between kills (the next waits for the last one's recovery)
GIVE_UP_S = 60.0             # ... up to this long
TRUTH_BOUND_M = 0.10         # per kill: true deviation from where the drone was at the kill
JUMP_BOUND_M = 0.02          # per kill: change of the estimate's offset from the truth
RMS_BOUND_M = 0.05           # over the whole HOLD


def _killer_class():
    spec = importlib.util.spec_from_file_location("long_hold_tool", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.Killer


def test_each_pipeline_stage_killed_mid_hold_resumes(tmp_path):
    stack = DemoStack(config.Settings(), seed=1, ephemeral_ports=True, runtime_dir=str(tmp_path),
                      extra_sets=["recorder.enabled=false"])
    with stack.connected("resume-test") as (client, truth):
        killer = _killer_class()(client, truth, BETWEEN_S, KILLED, rounds=1, give_up_s=GIVE_UP_S)
        map_points: list[int] = []

        def during_hold(tel) -> bool:
            if not map_points:
                map_points.append(tel.map_points)
                if not tel.map_points:
                    return True            # no map: nothing this test is about (asserted below)
            killer(tel)
            return killer.done

        res = fly_mission(client, len(KILLED) * (GIVE_UP_S + BETWEEN_S), print, truth, during_hold=during_hold,
                          status_every_s=2.0)
        kills = killer.figures()
    for k in kills:
        print(f"{k['stage']}: back after {k['back_s']} s, deviation {k['moved_max_m'] * 100:.1f} cm from the "
              f"position at the kill ({k['dev_max_m'] * 100:.1f} cm from the HOLD start), offset moved {k['jump_m']}; "
              f"{k['resumed']}")
    print("mission:", res)
    assert map_points and map_points[0] > 0, "the map was not initialised before HOLD"
    assert [k["stage"] for k in kills] == KILLED, "not every stage was killed"
    for k in kills:
        name = k["stage"]
        assert k["resume_name"] == "resumed", (name, k["resumed"] or "no resume Event")
        assert k["back_s"] is not None, f"{name}: HOLD with good vision never came back"
        assert k["hold_kept"], f"{name}: the hold point changed"
        assert not k["reanchored"], (name, k["reanchored"])
        assert k["jump_m"] is not None and k["jump_m"] <= JUMP_BOUND_M, (name, k["jump_m"])
        assert k["moved_max_m"] <= TRUTH_BOUND_M, (name, k["moved_max_m"], k["dev_max_m"])
    assert res["mode_at_end"] == "HOLD"
    assert res["truth_rms_m"] <= RMS_BOUND_M, res
