"""dronehold: keeps a Parrot AR.Drone 2 still in the air with monocular visual SLAM,
a delay-compensating EKF and PID position hold.

Stages (each its own process in the daemon, or all in one process in lockstep):
link -> tracker -> mapper -> ekf -> controller, connected by the messages in
`dronehold.messages`.
"""

__version__ = "0.1.0"
