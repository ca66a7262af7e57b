"""The scale manoeuvre's height profile: up until reached, a dwell, down, done;
a leg the drone cannot finish times out instead of hanging HOLD."""

from dronehold.controller.manoeuvre import DWELL_S, LEG_TIMEOUT_S, ScaleManoeuvre


def test_climb_dwell_descend_done():
    m = ScaleManoeuvre(0.3)
    assert m.z_offset(0.0, 1.0, 1.0) == 0.3           # climbing
    assert m.z_offset(1.0, 1.29, 1.0) == 0.3 and m.phase == "top"
    assert m.z_offset(1.0 + DWELL_S, 1.30, 1.0) == 0.3 and m.phase == "down"
    assert m.z_offset(2.0, 1.15, 1.0) == 0.0 and not m.done
    assert m.z_offset(3.0, 1.01, 1.0) == 0.0 and m.done


def test_a_climb_that_cannot_be_made_times_out():
    m = ScaleManoeuvre(0.3)
    m.z_offset(0.0, 1.0, 1.0)
    m.z_offset(LEG_TIMEOUT_S + 0.01, 1.05, 1.0)       # a ceiling: never reached
    assert m.phase == "top"
    m.z_offset(LEG_TIMEOUT_S + DWELL_S + 0.02, 1.05, 1.0)
    m.z_offset(2 * LEG_TIMEOUT_S + DWELL_S + 0.1, 1.05, 1.0)
    assert m.done
