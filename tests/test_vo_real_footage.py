"""Real hand-held footage: TUM RGB-D fr1/rpy (Kinect, fast roll/pitch/yaw, blur, rolling shutter).

Only a short slice of the sequence is read. The ground truth scores the result; nothing in
the pipeline sees it."""

import numpy as np

from dronehold.geometry import R_from_quat, so3_log
from dronehold.app import vo
from dronehold.vision.sbi import rotation_between, small_blurry_image

SLICE = 90          # frames: 3 s of footage


def _slice(d, n=SLICE, step=1):
    files = vo.list_images(d / "images")
    times = vo.read_times(d / "times.txt", files)
    return files[: n * step: step], times[: n * step: step]


def _gt_rotation(gt: np.ndarray, t: float) -> np.ndarray:
    k = int(np.argmin(np.abs(gt[:, 0] - t)))
    return R_from_quat(gt[k, 4:8])


def test_thumbnail_rotation_follows_the_real_camera(tum_fr1_rpy):
    """The small-blurry-image rotation between frames 3 apart (~0.1 s, up to ~10 deg here)
    against the motion-capture rotation: a fraction of the motion itself."""
    cam, flip = vo.load_vo_camera(tum_fr1_rpy / "calib.toml")
    files, times = _slice(tum_fr1_rpy, 30, 3)
    gt = np.loadtxt(tum_fr1_rpy / "gt.tum")
    sbis = [small_blurry_image(img) for img in vo.iter_images(files, cam, flip)]
    err, motion = [], []
    for i in range(1, len(sbis)):
        R_true = _gt_rotation(gt, times[i]).T @ _gt_rotation(gt, times[i - 1])   # camera i from camera i-1
        R = rotation_between(cam, sbis[i - 1], sbis[i])
        assert R is not None
        err.append(np.degrees(np.linalg.norm(so3_log(R.T @ R_true))))
        motion.append(np.degrees(np.linalg.norm(so3_log(R_true))))
    assert np.median(motion) > 2.0
    assert np.median(err) < 1.0 and np.median(err) < 0.25 * np.median(motion)


def test_vo_starts_and_tracks_on_fr1_rpy(tum_fr1_rpy):
    """`dronehold vo` on the first 3 s: a map within 1 s (the issue's target: 3 s), poses
    for most later frames, ATE (Sim(3)) within the target's 3 cm."""
    cam, flip = vo.load_vo_camera(tum_fr1_rpy / "calib.toml")
    files, times = _slice(tum_fr1_rpy)
    res = vo.run_vo(vo.iter_images(files, cam, flip), times, cam)
    assert 0 <= res.init_frame and times[res.init_frame] - times[0] < 1.0
    later = res.frames - res.init_frame
    assert len(res.times) >= 0.5 * later
    assert res.good + res.bad == len(res.times)
    rmse, _, n = vo.ate(res, *vo.read_tum(tum_fr1_rpy / "gt.tum"))
    assert n == len(res.times) and rmse < 0.03
