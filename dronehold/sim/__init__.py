"""The simulated AR.Drone 2: `scene` (TOML scenes and disturbance profiles),
`render` and `textures` (the front camera), `physics` and `firmware` (the
airframe and its onboard loops), `sensors` (navdata with noise and bias),
`video` (PaVE/H.264), `core.SimDrone` (the lockstep drone) and `server` (the
same drone on the real ports, `dronehold sim`)."""
