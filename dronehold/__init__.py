"""dronehold: keeps a Parrot AR.Drone 2 still in the air with monocular visual SLAM,
a delay-compensating EKF and PID position hold.

Stages (each its own process in the daemon, or all in one process in lockstep):
link -> tracker -> mapper -> ekf -> controller, connected by the messages in
`dronehold.messages`.
"""

import os as _os

# Every stage is single-threaded by design (one process per stage). A multi-threaded
# BLAS only adds contention there: small matrix inverses stalled for tens of ms
# under load on a 2-core machine. Set before numpy is first imported; a user's
# explicit setting wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
