"""Map anchoring across stages when messages arrive as in the process runtime:
the second init keyframe long after the first (longer than the mapper's rolling
State history), States arriving late and out of order, and no State near keyframe 1."""

from pathlib import Path

import numpy as np
import pytest

from dronehold.camera import Camera
from dronehold.config import Settings
from dronehold.frames import WorldFromMap
from dronehold.geometry import T_world_from_cam, pose16
from dronehold.mapper.stage import STATE_HISTORY_S, MapperStage
from dronehold.bench.synthetic_map import hover_pose
from dronehold.messages import Keyframe, MapUpdate, Navdata, State, VisualPose
from dronehold.ekf.stage import EkfStage

REPO = Path(__file__).resolve().parent.parent
SETTINGS = Settings()
CAM = Camera.from_settings(SETTINGS.camera)


@pytest.fixture(scope="module")
def images():
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    r = Renderer(Scene.load(REPO / "etc" / "scenes" / "room.toml"), CAM)
    return r.render(hover_pose(0.0), noise_seed=1), r.render(hover_pose(0.1), noise_seed=2)


def _kf(img, t):
    return Keyframe(t=t, reason="init", width=img.shape[1], height=img.shape[0], image=img.tobytes(), quality="good")


def _state(t, x):
    # the EKF's estimate moves with time, so a State from the wrong time gives a wrong anchor
    return State(t=t, x=x, y=-0.2, z=0.9, yaw_deg=5.0 * x, roll_deg=1.0, pitch_deg=-2.0)


def _of(out, cls):
    return [m for m in out if isinstance(m, cls)]


def test_anchor_is_the_state_at_keyframe_1_even_after_a_long_wait(images):
    st = MapperStage(SETTINGS, CAM)
    t1 = 1.0
    for k in range(15):                     # States up to 0.3 s after keyframe 1 (keyframe 1 comes in then)
        st.handle(_state(0.0 + 0.02 * k, 0.1 * k))
    st.handle(_kf(images[0], t1 - 0.72))    # keyframe 1 at t=0.28: the State at 0.28 has x=1.4
    # late and out-of-order States keep coming for longer than the rolling history
    ts = np.arange(0.30, 0.30 + 3 * STATE_HISTORY_S, 0.01)
    rng = np.random.default_rng(3)
    order = np.argsort(ts + rng.uniform(0, 0.08, len(ts)))
    for i in order:
        st.handle(_state(float(ts[i]), 10.0 + float(ts[i])))
    out = st.handle(_kf(images[1], float(ts[-1])))
    (upd,) = _of(out, MapUpdate)
    a = WorldFromMap.from_list(upd.world_from_map)
    T = T_world_from_cam(np.array([1.4, -0.2, 0.9]), np.radians(1.0), np.radians(-2.0), np.radians(7.0), 0.2)
    np.testing.assert_allclose(a.R, T[:3, :3], atol=1e-6)
    np.testing.assert_allclose(a.t, T[:3, 3], atol=1e-6)


def test_no_state_near_keyframe_1_sends_no_anchor_and_the_ekf_anchors_at_its_pose(images):
    st = MapperStage(SETTINGS, CAM)
    for k in range(10):
        st.handle(_state(5.0 + 0.05 * k, 0.3))       # States, but 4 s after keyframe 1
    st.handle(_kf(images[0], 1.0))
    out = st.handle(_kf(images[1], 6.0))
    (upd,) = _of(out, MapUpdate)
    assert upd.world_from_map == []
    assert "map_unanchored" in [e.name for e in out if hasattr(e, "name")]
    assert st.counts["unanchored_maps"] == 1

    # the EKF self-anchors: the first visual pose lands where the filter is (no jump)
    ekf = EkfStage(SETTINGS)
    for k in range(400):                               # 2 s of hovering navdata at 0.9 m
        ekf.handle(Navdata(t=0.005 * k, drone_seq=k + 1, state=1, ctrl_state=4 << 16, altitude_m=0.9,
                           battery_pct=80))
    before = ekf.current_state()
    ekf.handle(upd)
    ekf.handle(VisualPose(t=before.t - 0.1, quality="good", T_map_from_cam=pose16(np.eye(4)), n_found=300,
                          map_id=upd.map_id))
    after = ekf.current_state()
    assert ekf.info()["self_anchored"] == [upd.map_id]
    assert abs(after.z - before.z) < 0.05
    assert abs(after.x - before.x) < 0.05 and abs(after.y - before.y) < 0.05
