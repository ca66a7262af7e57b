"""`dronehold vo` end to end: a rendered room flight (accuracy) and the real capture (clean refusal)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from dronehold.camera import Camera, calibration_toml
from dronehold.config import Settings
from dronehold.mapper.align import path_length, umeyama_sim3
from dronehold.bench.synthetic_map import room_flight
from dronehold.app import vo

REPO = Path(__file__).resolve().parent.parent
CAM = Camera.from_settings(Settings().camera)


@pytest.mark.slow
def test_vo_room_flight(tmp_path, capsys):
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    r = Renderer(Scene.load(REPO / "etc" / "scenes" / "room.toml"), CAM)
    ts, poses = room_flight(5.0, 30.0)
    (tmp_path / "img").mkdir()
    for i, P in enumerate(poses):
        cv2.imwrite(str(tmp_path / "img" / f"{i:05d}.png"), r.render(P, noise_seed=i))
    (tmp_path / "cal.toml").write_text(calibration_toml(CAM))
    (tmp_path / "times.txt").write_text("".join(f"{t:.6f}\n" for t in ts))
    vo.write_tum(tmp_path / "gt.txt", list(ts), list(poses))
    rc = vo.main(["--images", str(tmp_path / "img"), "--calib", str(tmp_path / "cal.toml"), "--times",
                  str(tmp_path / "times.txt"), "--out", str(tmp_path / "traj.txt"), "--gt", str(tmp_path / "gt.txt")])
    out = capsys.readouterr()
    print(out.out)
    assert rc == 0
    assert "ATE after Sim(3) alignment" in out.out and "keyframes" in out.out
    assert "frame 150/150" in out.err                       # progress
    t_est, xyz_est = vo.read_tum(tmp_path / "traj.txt")
    # automatic initialisation within the first second, no frame lost after it
    assert len(t_est) > 120 and t_est[0] < 1.0
    k = np.searchsorted(ts, t_est - 1e-6)
    G = poses[k, :3, 3]
    s, R, t = umeyama_sim3(xyz_est, G)
    rmse = float(np.sqrt(np.mean(np.sum((s * xyz_est @ R.T + t - G) ** 2, axis=1))))
    assert rmse / path_length(G) < 0.01


def test_vo_real_capture_refuses_cleanly(tmp_path, ardrone_data, capsys):
    """The real capture (drone standing still) cannot initialise a map: vo says so."""
    from dronehold.link.video import H264Decoder
    from dronehold.protocol.pave import PaveFramer

    dec = H264Decoder()
    (tmp_path / "img").mkdir()
    n = 0
    for h, p in PaveFramer().feed((ardrone_data / "video-pave64.bin").read_bytes()):
        im = dec.decode(h, p)
        if im is not None:
            cv2.imwrite(str(tmp_path / "img" / f"{n:03d}.png"), im)
            n += 1
    (tmp_path / "cal.toml").write_text(calibration_toml(CAM))
    rc = vo.main(["--images", str(tmp_path / "img"), "--calib", str(tmp_path / "cal.toml"),
                  "--out", str(tmp_path / "traj.txt"), "--quiet"])
    out = capsys.readouterr()
    assert rc == 1
    assert f"frames {n}: {n} before the map" in out.out
    assert "never initialised" in out.err
    lines = (tmp_path / "traj.txt").read_text().splitlines()
    assert len(lines) == 1 and lines[0].startswith("#")      # a header, no poses


def test_vo_cli_errors(tmp_path):
    from dronehold.cli import main as cli_main

    (tmp_path / "empty").mkdir()
    (tmp_path / "cal.toml").write_text(calibration_toml(CAM))
    assert cli_main(["vo", "--images", str(tmp_path / "empty"), "--calib", str(tmp_path / "cal.toml"),
                     "--out", str(tmp_path / "t.txt")]) == 1
    assert cli_main(["vo", "--images", str(tmp_path / "empty"), "--calib", str(tmp_path / "missing.toml"),
                     "--out", str(tmp_path / "t.txt")]) == 1
