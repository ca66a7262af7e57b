"""The metric scale in a lockstep flight (room, calm): 10 s after the map's
initialisation, with the first HOLD's scale manoeuvre, the effective scale the EKF
applies is within 6 % of the map's true scale (Sim(3) fit of the tracker's camera
path to the simulator's truth; the init move alone leaves it 25-30 % off), and its
claimed sigma covers the error. (Issue 14's target is 3 %: this map is not
isotropic, its horizontal scale differs from the vertical one the sonar measures
by ~10-20 %, see docs/scale.md.)"""

import pytest

from dronehold import config
from dronehold.bench import hold
from dronehold.bench.scale import _ScaleLog, true_scale


@pytest.mark.slow
def test_scale_within_6_percent_10_s_after_map_init():
    settings = config.load(config.DEFAULT_CONFIG).replace(mapper={"scale_manoeuvre": True})
    log = _ScaleLog()
    f = hold.take_off_and_hold(settings, config.SCENES_DIR / "room.toml", hold.PROFILES["calm"], "dronehold", 1,
                               extra_subscriber=log)
    assert f.t_map_init is not None, f.watch.events
    hold._run_until(f.rt, f.t_map_init + 10.0)
    f.rt.close()
    truth = true_scale(f.trace, f.t_map_init, f.t_map_init + 10.0)
    assert truth is not None
    _, scale, sigma, confidence = log.at(f.t_map_init + 10.0)
    err = scale / truth - 1.0
    print(f"scale {scale:.3f} +- {sigma:.3f} m/unit, true {truth:.3f}: error {100 * err:+.2f} %, "
          f"confidence {confidence:.2f}")
    assert abs(err) <= 0.06
    assert abs(scale - truth) <= 3.0 * sigma
