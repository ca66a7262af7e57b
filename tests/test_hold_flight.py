"""The experiment of the reference thesis (Škoda 2014) in lockstep, in every shipped scene: take off, initialise
the map, HOLD, push 20 cm, and the drone must be back near the hold point 20 s
later (measured on the simulator's ground truth). The bound is the thesis's
result (8 cm); the real figures are in docs/results.md and `dronehold bench hold`.

The same flight scores the visual SLAM (issue 5): the tracker's camera path of the
last map, from its initialisation to the end, Sim(3)-aligned to the true camera
path, must have an ATE <= 1 % of the path length, and in the texture-rich room no
frame may be "lost" while holding. A pose paired with the truth of a neighbouring
frame must score clearly worse (the pairing by frame number is what is measured)."""

from __future__ import annotations

import pytest

from dronehold.config import SCENES_DIR, Settings
from dronehold.errors import DroneholdError
from dronehold.bench.hold import figures, PROFILES, run_experiment, vision_figures
from hold_helpers import assert_held_within_seed_bound

SCENES = sorted(SCENES_DIR.glob("*.toml"))

# Known failures, kept visible (strict: a fix must unmark them). None now: the
# corridor failed (4-11 m) until the EKF's optical-flow check (dronehold/ekf/delay.py):
# its plain floor gives the flow no lock, and the flow's ~0 velocity at 200 Hz
# out-voted the 15 Hz visual poses until the hold oscillated into the wall.
KNOWN_BAD: dict[str, str] = {}


def _scene_param(p):
    if p.stem in KNOWN_BAD:
        return pytest.param(p, id=p.stem, marks=pytest.mark.xfail(strict=True, reason=KNOWN_BAD[p.stem]))
    return pytest.param(p, id=p.stem)


@pytest.mark.slow
@pytest.mark.parametrize("scene_file", [_scene_param(p) for p in SCENES])
def test_hold_after_push_within_seed_result(scene_file):
    result, traces = run_experiment(Settings(), scene_file, "calm", push_m=0.2, duration_s=20.5, seed=1,
                                    variants=("dronehold",), pre_push_s=6.0)
    fig = assert_held_within_seed_bound(result)
    # vision vs truth on the same flight
    assert fig["vision_frames"] > 500, fig
    assert fig["vision_ate_pct"] is not None and fig["vision_ate_pct"] <= 1.0, fig
    if scene_file.stem == "room":
        assert fig["vision_lost_frames"] == 0, fig
    off = vision_figures(traces[0], frame_offset=10)          # a third of a second late
    assert off["vision_ate_m"] > 1.5 * fig["vision_ate_m"], (off, fig)


def test_bad_arguments_are_clear_errors():
    s = Settings()
    with pytest.raises(DroneholdError, match="profile"):
        run_experiment(s, SCENES[0], "storm")
    with pytest.raises(DroneholdError, match="no scene file"):
        run_experiment(s, SCENES_DIR / "nope.toml")
    with pytest.raises(DroneholdError, match="duration"):
        run_experiment(s, SCENES[0], duration_s=5.0)
    with pytest.raises(DroneholdError, match="push"):
        run_experiment(s, SCENES[0], push_m=0.0)
    assert set(PROFILES) == {"calm", "wind", "occlusion"}


def test_figures_from_a_synthetic_trace():
    from dronehold.bench.hold import SAMPLE_S, Trace

    tr = Trace("dronehold", t_hold=0.0, t_push=10.0, ref_xy=(1.0, 2.0))
    n = int(32.0 / SAMPLE_S)
    for i in range(n):
        t = i * SAMPLE_S
        if t < 10.0:
            dx = 0.01                                  # holding 1 cm off
        elif t < 11.0:
            dx = 0.2 * (t - 10.0)                      # pushed 20 cm along +x
        elif t < 13.0:
            dx = 0.2 - 0.15 * (t - 11.0)               # back, 10 cm past the point
        else:
            dx = -0.1 + 0.1 * min(1.0, (t - 13.0))     # and settled on it
        tr.t.append(t)
        tr.xy.append((1.0 + dx, 2.0))
        tr.vision_lost.append(12.0 <= t < 12.5)
        tr.est_err.append(abs(dx) / 2)
    f = figures(tr, push_dir_deg=90.0)
    assert f["rms_hold_m"] == pytest.approx(0.01) and f["max_hold_m"] == pytest.approx(0.01)
    assert f["peak_push_m"] == pytest.approx(0.2, abs=0.005)
    assert f["return_s"] == pytest.approx(1.0 + 0.15 / 0.15, abs=0.05)   # within 5 cm at t = 12.0
    assert f["overshoot_m"] == pytest.approx(0.1, abs=0.005)
    assert f["dev_20s_m"] == pytest.approx(0.0, abs=1e-9)
    assert f["dev_20s_vs_prepush_m"] == pytest.approx(0.01, abs=1e-6)
    assert f["vision_lost_s"] == pytest.approx(0.5, abs=SAMPLE_S + 1e-9)
    assert f["est_rms_hold_m"] == pytest.approx(0.005)


def test_seed_summary_takes_median_and_worst_and_never_back_is_worst():
    from dronehold.bench.hold import format_seed_table, parse_seeds, summarise_seeds

    assert parse_seeds("1-3,7") == [1, 2, 3, 7] and parse_seeds("5") == [5]
    for bad in ("3-1", "a", ","):
        with pytest.raises(DroneholdError, match="seeds"):
            parse_seeds(bad)

    def one(seed, dev, ret, occ=None):
        fig = {"dev_20s_m": dev, "rms_hold_m": dev / 2, "max_hold_m": dev, "return_s": ret,
               "occlusion_max_m": occ, "init_ok": True}
        return {"scene": "room", "scene_file": "room.toml", "profile": "calm", "seed": seed, "push_m": 0.2,
                "push_direction_deg": 90.0, "duration_s": 21.0, "variants": {"dronehold": fig}}

    s = summarise_seeds([one(1, 0.01, 1.0), one(2, 0.03, None), one(3, 0.02, 2.0)])
    med, worst = s["median"]["dronehold"], s["worst"]["dronehold"]
    assert med["dev_20s_m"] == pytest.approx(0.02) and worst["dev_20s_m"] == pytest.approx(0.03)
    assert med["rms_hold_m"] == pytest.approx(0.01)
    assert med["return_s"] == pytest.approx(2.0) and worst["return_s"] is None    # seed 2 never came back
    assert med["occlusion_max_m"] is None                                          # does not apply
    assert [r["seed"] for r in s["seeds"]] == s["seed_list"] == [1, 2, 3]
    s2 = summarise_seeds([one(1, 0.01, None), one(2, 0.03, None), one(3, 0.02, 2.0), one(4, 0.02, 1.0)])
    assert s2["median"]["dronehold"]["return_s"] is None                          # most seeds never came back
    assert "never" in format_seed_table(s)


@pytest.mark.slow
def test_hold_in_wind_median_over_three_seeds():
    """The room in the wind profile (steady 0.4 m/s + 0.25 m/s gusts): the disturbance
    observer's feed-forward holds the drone; median RMS over 3 seeds within the issue's
    4 cm (the integral alone gave 5-8 cm). No push here: holding in the gusts is what
    the observer changes, and three full push flights would not fit the CI budget."""
    from dronehold.bench.hold import fly

    rms = []
    settings = Settings()
    assert settings.control.disturbance_observer                       # the default
    for seed in (1, 2, 3):
        trace = fly(settings, SCENES_DIR / "room.toml", PROFILES["wind"], "dronehold", seed, push_m=0.2,
                    push_dir_deg=90.0, duration_s=0.0, pre_push_s=6.0)
        fig = figures(trace, 90.0)
        assert fig["init_ok"], trace.events
        rms.append(fig["rms_hold_m"])
    rms.sort()
    assert rms[1] <= 0.04, rms
