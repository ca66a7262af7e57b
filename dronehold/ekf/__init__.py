"""State estimation: the delay-compensating 10-state EKF and the metric scale.

`stage.EkfStage` is the pipeline stage; `delay.DelayedFusion` applies every
measurement at its capture time over `filter.Ekf` (filterpy), with the flight
model in `model`, the measurement models in `sensors` and the scale estimator
in `scale`. Synthetic flights with ground truth for the tests and `dronehold
bench ekf` are `dronehold.bench.ekf_scenario`.
"""
