"""The PTAM-style visual tracker: per-frame camera pose against the mapper's map.

`replica` holds the tracker's copy of the map (applies MapUpdate deltas),
`tracker` does the two-stage patch search and pose update for one frame,
`pose` the robust Gauss-Newton pose optimisation with the `mestimator`,
`relocaliser` recovers after tracking is lost, and `stage` is the pipeline
stage around them (Frame/State/MapUpdate/OperatorRequest in, VisualPose and
Keyframe out). `dronehold.bench.tracker` measures the per-frame cost.
"""
