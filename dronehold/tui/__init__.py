"""The operator's terminal: the textual TUI (`dronehold tui`, app.py) and the
minimal keyboard teleop (`dronehold teleop`, teleop.py), both clients of the
daemon's operator API and telemetry (dronehold.client), never of the drone.
keys.py is the key map they share; view.py the operator's picture of the
drone; one module per pane (trajectory, indicators, camera_view, event_log,
help, start)."""
