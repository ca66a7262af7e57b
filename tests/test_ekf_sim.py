"""The EKF on the simulator's own navdata bytes (decoded by LinkCore) against the
simulator's truth. The simulated camera's pose (truth + noise, 100-150 ms late, as
a tracker would report it) stands in for the tracker, so only the EKF is tested;
the simulator's physics, sensor noise, biases and latencies are its own."""

import math

import numpy as np
import pytest

from dronehold import config
from dronehold.frames import WorldFromMap
from dronehold.messages import Command, MapUpdate, Navdata, PredictedState, State, VisualPose


@pytest.mark.slow
def test_ekf_on_simulated_navdata_against_simulator_truth():
    sim_core = pytest.importorskip("dronehold.sim.core")
    link_core = pytest.importorskip("dronehold.link.core")
    from dronehold.ekf.stage import EkfStage

    s = config.Settings()
    drone = sim_core.SimDrone.from_scene_file(str(config.SCENES_DIR / "room.toml"), s, seed=3, video=False)
    link = link_core.LinkCore(s)
    ekf = EkfStage(s)
    rng = np.random.default_rng(7)
    start = drone.truth().position_m.copy()
    # map frame = simulator world; the anchor puts it into the EKF's world (origin at the start, same heading)
    anchor = WorldFromMap(1.0, np.eye(3), -start)
    states, preds, truths, visual = [], [], [], []
    pending: list[tuple[float, object]] = []          # (delivery time, VisualPose)

    def feed(msgs):
        for m in msgs:
            if isinstance(m, (Navdata, Command, VisualPose, MapUpdate)):
                for o in ekf.handle(m):
                    (preds if isinstance(o, PredictedState) else states if isinstance(o, State) else []).append(o)

    drone.receive_navdata_init(0.0)
    k, t, ready_t, next_frame, frame = 0, 0.0, None, None, 0
    while t < 13.0:
        t_send = (k + 1) * s.link.send_period_s
        t_next = drone.next_event_time()
        t = min(t_send, t_next if t_next is not None else t_send, t + 0.005)
        for out in drone.take_outgoing(t):
            if out.channel == "navdata":
                feed(link.on_navdata(out.data, t))
        tr = drone.truth()
        truths.append((tr.t, *tr.position_m, math.degrees(tr.yaw)))
        if next_frame is not None and t >= next_frame:
            frame += 1
            T = drone.truth_camera_pose()
            T[:3, 3] += 0.02 * rng.standard_normal(3)
            if frame == 1:
                pending.append((t + 0.12, MapUpdate(t=t, map_id=1, reset=True, world_from_map=anchor.to_list())))
            pending.append((t + rng.uniform(0.10, 0.15), VisualPose(t=t, frame_number=frame, quality="good",
                                                                    T_map_from_cam=T.ravel().tolist(), n_found=150,
                                                                    map_id=1)))
            visual.append((t, T[:3, 3] - start))
            next_frame += 1.0 / 30.0
        due = [p for p in pending if p[0] <= t]
        pending = [p for p in pending if p[0] > t]
        feed([m for _, m in sorted(due, key=lambda p: p[0])])
        if t >= t_send - 1e-12:
            k += 1
            if ready_t is not None and t > ready_t + 4.0:
                ph = t - ready_t - 4.0
                cmd = Command(t=t, kind="move", roll=0.15 * math.sin(1.3 * ph), pitch=-0.12 * math.cos(0.9 * ph),
                              gaz=0.2 * math.sin(0.7 * ph), yaw=0.1)
                link.on_message(cmd, now=t)
                feed([cmd])
                if next_frame is None:
                    next_frame = t
            for datagram in link.datagrams_due(t):
                drone.receive_at(datagram, t)
            feed(link.drain_outputs())
            if link.ready and ready_t is None:
                ready_t = t
                link.on_message(Command(kind="takeoff"), now=t)
    assert ready_t is not None
    T = np.array(truths)

    def truth_pos(tt):
        return np.stack([np.interp(tt, T[:, 0], T[:, c]) - start[c - 1] for c in (1, 2, 3)], axis=1)

    st = np.array([x.t for x in states])
    sel = st > ready_t + 6.0                           # vision running for 2 s, commands flying the drone
    p = np.array([[x.x, x.y, x.z] for x in states])
    err = np.linalg.norm(p - truth_pos(st), axis=1)
    filtered = float(np.sqrt(np.mean(err[sel] ** 2)))
    cur_at_effect = float(np.sqrt(np.mean(np.sum((p - truth_pos(st + 0.1)) ** 2, axis=1)[sel])))
    pt = np.array([x.t for x in preds])
    pp = np.array([[x.x, x.y, x.z] for x in preds])
    psel = pt > ready_t + 6.1
    pred_at_effect = float(np.sqrt(np.mean(np.sum((pp - truth_pos(pt)) ** 2, axis=1)[psel])))
    # capture times of the poses handed to the filter
    vt = np.array([v[0] for v in visual])
    info = ekf.info()
    print(f"\n[ekf+sim] position RMSE: filtered {filtered:.4f} m, predicted at effect {pred_at_effect:.4f} m, "
          f"current at effect {cur_at_effect:.4f} m; navdata late {info['navdata_late']}, "
          f"gated {info['vision_gated']}, fused {info['vision_fused']}")
    assert len(states) > 0.8 * 200 * (13.0 - ready_t - 1.0)      # a State per full-mode navdata
    assert info["vision_fused"] > 0.9 * np.sum(vt > ready_t + 4.0) - 5
    assert filtered < 0.02 * math.sqrt(3)                       # below the injected visual noise
    assert pred_at_effect < cur_at_effect
    z_err = np.abs(p[:, 2] - truth_pos(st)[:, 2])
    assert z_err[st > ready_t + 2.0].max() < 0.1                 # take-off through the ultrasonic's dead zone
    assert all(x.flying for x in states[-100:])
