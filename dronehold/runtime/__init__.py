"""Runtimes that drive the stages: `lockstep` (one process, simulated time) and
`process` (one OS process per stage over ZeroMQ) with its `supervisor`. They
run whatever stages they are given: which stages form the daemon is
`dronehold.app.daemon`."""
