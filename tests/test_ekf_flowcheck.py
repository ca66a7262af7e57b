"""Optical flow without lock (a textureless floor): the navdata velocity reads ~0
while the drone moves. The flow check measures its disagreement with vision and
stops it out-voting the camera."""

from dronehold.config import Settings
from dronehold.bench import ekf_scenario as scenario


def _run(flow_locked: bool, unlocked_sigma: float):
    flight = scenario.generate(scenario.Scenario(duration_s=16.0, seed=4, nav_flow_locked=flow_locked))
    settings = Settings().replace(ekf={"nav_velocity_unlocked_sigma_m_s": unlocked_sigma})
    return scenario.run_stage(flight, settings)


def test_unlocked_flow_is_detected_and_distrusted():
    checked = _run(False, Settings().ekf.nav_velocity_unlocked_sigma_m_s)
    unchecked = _run(False, Settings().ekf.nav_velocity_sigma_m_s)   # the same as trusting it
    f_checked, f_unchecked = scenario.figures(checked, t_from=4.0), scenario.figures(unchecked, t_from=4.0)
    err = checked.stage.fusion.flow_miss_ratio
    print(f"unlocked flow: flow misses {err:.0%} of the motion; filtered RMSE {f_checked['filtered']:.3f} m with the check, "
          f"{f_unchecked['filtered']:.3f} m without; predicted {f_checked['predicted_at_effect']:.3f} vs {f_unchecked['predicted_at_effect']:.3f} m")
    assert checked.stage.fusion.flow_unlocked and err > 0.7
    # the State says so: suspected from a few windows on, before the verdict ("unverified" first)
    seen = list(dict.fromkeys(s.flow for s in checked.states))
    assert seen == ["unverified", "suspect", "unlocked"], seen
    assert f_checked["filtered"] < 0.8 * f_unchecked["filtered"]
    assert f_checked["predicted_at_effect"] < 0.8 * f_unchecked["predicted_at_effect"]


def test_locked_flow_is_left_alone():
    run = _run(True, Settings().ekf.nav_velocity_unlocked_sigma_m_s)
    assert not run.stage.fusion.flow_unlocked and run.stage.fusion.flow_miss_ratio < 0.4   # biased but locked: trusted
    assert {s.flow for s in run.states} == {"unverified", "locked"}
