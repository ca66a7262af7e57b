"""Runtimes that drive the stages: `lockstep` (one process, simulated time) and
`process` (the daemon: one OS process per stage over ZeroMQ)."""
