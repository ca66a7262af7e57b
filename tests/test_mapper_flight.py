"""The mapper in the loop with the real tracker on a rendered flight through the room:
trajectory accuracy (ATE after Sim(3) alignment) as a fraction of the path length."""

from pathlib import Path

import numpy as np
import pytest

from dronehold.camera import Camera
from dronehold.config import Settings
from dronehold.geometry import pose16
from dronehold.mapper.align import path_length, umeyama_sim3
from dronehold.mapper.stage import MapperStage
from dronehold.bench.synthetic_map import room_flight
from dronehold.messages import Keyframe, MapUpdate

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_room_flight_ate_below_one_percent():
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene
    from dronehold.tracker.replica import MapReplica
    from dronehold.tracker.tracker import Tracker

    s = Settings()
    cam = Camera.from_settings(s.camera)
    r = Renderer(Scene.load(REPO / "etc" / "scenes" / "room.toml"), cam)
    ts, poses = room_flight(5.0, 30.0)
    images = [r.render(P, noise_seed=i) for i, P in enumerate(poses)]
    mapper = MapperStage(s, cam)
    replica = MapReplica(cam, s.tracker.levels, s.tracker.fast_thresholds)
    tracker = Tracker(cam, replica, s.tracker)

    def keyframe(i, reason, T=None):
        return Keyframe(t=float(ts[i]), frame_number=i, reason=reason, width=cam.width, height=cam.height,
                        image=images[i].tobytes(), T_map_from_cam=pose16(T) if T is not None else [], quality="good")

    def apply(out):
        for m in out:
            if isinstance(m, MapUpdate):
                replica.apply(m)

    # the init of the reference thesis (Škoda 2014): keyframe 1, slide ~10 cm right (done at 0.5 s), keyframe 2
    i2 = 15
    apply(mapper.handle(keyframe(0, "init")))
    apply(mapper.handle(keyframe(i2, "init")))
    assert mapper.maker.initialised
    est, quality = {}, []
    for i in range(i2, len(ts)):
        res = tracker.track(images[i])
        quality.append(res.quality)
        if res.quality != "lost":
            est[i] = res.T_map_from_cam
        if res.quality == "good" and mapper.maker.keyframe_wanted(res.T_map_from_cam, ts[i], "auto")[0]:
            apply(mapper.handle(keyframe(i, "auto", res.T_map_from_cam)))
        apply(mapper.tick(float(ts[i])))
    assert quality.count("lost") == 0
    assert len(mapper.maker.map.keyframes) >= 3          # the map grew along the flight
    idx = sorted(est)
    E = np.array([est[i][:3, 3] for i in idx])
    G = np.array([poses[i][:3, 3] for i in idx])
    sc, R, t = umeyama_sim3(E, G)
    rmse = float(np.sqrt(np.mean(np.sum((sc * E @ R.T + t - G) ** 2, axis=1))))
    length = path_length(G)
    print(f"room flight: ATE {rmse * 100:.2f} cm over {length:.2f} m = {100 * rmse / length:.2f} %, scale {sc:.3f}, "
          f"{len(mapper.maker.map.keyframes)} keyframes, {len(mapper.maker.map.points)} points")
    assert rmse / length < 0.01
    # the assumed 10 cm init baseline is the true one here: scale close to 1
    assert 0.9 < sc < 1.1
