"""The controller stage: four PIDs on the EKF's predicted state, the flight modes
(MANUAL, HOLD, GOTO, TAKEOFF, LAND, EMERGENCY) and the failsafes that override
them. `stage.ControllerStage` is what the runtimes drive."""
