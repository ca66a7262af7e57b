#!/usr/bin/env python3
"""`dronehold vo` on several slices of one image sequence: the whole of it, every 2nd
frame (half rate), and two later starts. One sequence run once is a poor measure of a
tracking change: whether a map survives a fast swing decides hundreds of frames, so a
change that helps on average can still lose one run. Prints, per slice, the first pose,
the frames with a pose after it, good / bad / lost, relocalisations, re-initialisations
and the ATE per map (Sim(3), as `dronehold vo --gt`); then the mean tracked fraction.

    python3 tools/vo_slices.py --data ../shared/data/tum_fr1_rpy

The folder holds images/, calib.toml, times.txt and gt.tum (the TUM layout of
`dronehold vo`'s inputs). The ground truth is read only to score.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dronehold.app import vo
from dronehold.errors import DroneholdError

SLICES = (("whole", slice(None)), ("half rate", slice(0, None, 2)), ("from frame 200", slice(200, None)),
          ("from frame 400", slice(400, None)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="folder with images/, calib.toml, times.txt, gt.tum")
    d = Path(ap.parse_args().data)
    camera, flip = vo.load_vo_camera(d / "calib.toml")
    files = vo.list_images(d / "images")
    times = vo.read_times(d / "times.txt", files)
    gt_t, gt_xyz = vo.read_tum(d / "gt.tum")
    fractions = []
    for name, sl in SLICES:
        f, t = files[sl], times[sl]
        res = vo.run_vo(vo.iter_images(f, camera, flip), t, camera)
        first = next(i for i, ti in enumerate(t) if ti >= res.times[0]) if res.times else len(t)
        n_after = len(t) - first
        fractions.append(len(res.times) / max(n_after, 1))
        ates = []
        for seg in res.segments():
            try:
                e, _, n = vo.ate(res, gt_t, gt_xyz, poses=seg)
                ates.append(f"{100 * e:.2f} cm ({n})")
            except DroneholdError:       # a map with fewer than 3 poses
                pass
        first_s = f"{t[first] - t[0]:.2f} s" if res.times else "none"
        print(f"{name}: first pose {first_s}, tracked {len(res.times)}/{n_after} ({100 * fractions[-1]:.0f} %), "
              f"good {res.good} bad {res.bad} lost {res.lost}, relocalisations {res.relocalisations}, "
              f"re-inits {len(res.reinit_frames)}; ATE per map {', '.join(ates) or '-'}", flush=True)
    print(f"mean tracked fraction {100 * np.mean(fractions):.0f} %")


if __name__ == "__main__":
    main()
