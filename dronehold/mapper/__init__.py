"""The PTAM-style mapper: builds and refines the map the tracker tracks against.

`stage.MapperStage` (the mapper process) wraps `mapper.MapMaker`, which uses
`vision.twoview` (initialisation), `associate` and `epipolar` (observations and
new points for each keyframe), `vision.ba` (bundle adjustment) and `map` (the
data); `mapfile` saves and loads maps, `align` scores trajectories (Umeyama
Sim(3)). Benchmarks and synthetic maps live in `dronehold.bench`.
"""
