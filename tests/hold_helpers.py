"""The hold bound of the reference thesis (Škoda 2014) as the flight tests assert it (tests/test_hold_flight.py, tests/test_corridor_hold.py)."""

SEED_BOUND_M = 0.08          # the thesis's result: 8 cm 20 s after a 20 cm push


def assert_held_within_seed_bound(result: dict) -> dict:
    """The dronehold variant of a `run_experiment` result initialised its map, is within the
    thesis's bound 20 s after the push and had vision while holding; returns its figures."""
    fig = result["variants"]["dronehold"]
    assert fig["init_ok"], result["events"]["dronehold"]
    assert fig["dev_20s_m"] is not None and fig["dev_20s_m"] < SEED_BOUND_M, fig
    assert fig["vision_lost_s"] < 2.0, fig
    return fig
