"""The commands that compose the product out of its layers: the daemon (which
stages, which runners), the demo launcher, replay, offline visual odometry and
camera calibration. The top of the import graph below the CLI: nothing else in
the package imports it."""
