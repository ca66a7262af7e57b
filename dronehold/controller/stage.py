"""ControllerStage: the thin pipeline node around `controller.core.Controller`.

Inputs: PredictedState (steers; triggers a command when one is due), State,
Navdata (flight status, battery, link watchdog), VisualPose (frame arrival time
for latency accounting), OperatorRequest, Event (the supervisor's stage-down
reports), Heartbeat (stage watchdog). Outputs: Command (to the link and the
EKF's command queue), Event (mode changes, failsafes on/off, refused requests).
`tick` runs at 50 Hz so the failsafe timers fire even when no state arrives.

When a steering state arrives, a command is made at once if it is the first
state holding a new visual pose (`Controller.vision_in_state`, with `[control]
command_on_vision`): that command is marked `send_now`, so the link sends it
without waiting for its next 30 ms slot, and the path frame -> tracker -> ekf
-> controller -> link -> socket has no timer wait left, only the wait for the
EKF's next navdata (5 ms apart at 200 Hz, but WiFi delivers them in bursts:
gaps up to ~20 ms in the simulator). Otherwise a command is made when one is due
(`command_period_s` after the previous one), on a state or at a tick.

States, predicted states and visual poses are latest-only inputs (a CONFLATE
socket each in the process runtime): the controller needs only the newest, and
after a stall (a loaded machine) an ordinary queue made it steer its next
command on the oldest queued state — up to a few hundred ms old — since a
command is made on the first state that finds one due.

Restart as resume (docs/restart.md): a restarted controller takes its mode,
HOLD point or GOTO target from the newest Command the api saw, and its gains
from the api's copy of its heartbeat (`resume_from`): HOLD stays HOLD on the
same point. As a source it keeps the newest State for a restarted EKF.
"""

from __future__ import annotations

from typing import ClassVar

from dronehold.config import Settings
from dronehold.controller.core import Controller
from dronehold.errors import DroneholdError
from dronehold.messages import Event, Heartbeat, Message, Navdata, OperatorRequest, PredictedState, State, VisualPose
from dronehold.stage import Resumed, Stage


class ControllerStage(Stage):
    name: ClassVar[str] = "controller"
    inputs = (PredictedState, State, Navdata, VisualPose, OperatorRequest, Event, Heartbeat)
    latest_only = (PredictedState, State, VisualPose)
    tick_hz: ClassVar[float] = 50.0
    resume_from: ClassVar[tuple[str, ...]] = ("api",)

    def __init__(self, settings: Settings) -> None:
        super().__init__(settings)
        self.core = Controller(settings)

    def handle(self, msg: Message) -> list[Message]:
        out = self.core.on_message(msg)
        steering = PredictedState if self.settings.control.steer_on == "predicted" else State
        if type(msg) is steering:
            if self.core.vision_in_state() and self.settings.control.command_on_vision:
                out += self.core.step(self.core.now, send_now=True)
            elif self.core.due(self.core.now):
                out += self.core.step(self.core.now)
        return out

    def tick(self, now: float) -> list[Message]:
        if self.core.due(now):
            return self.core.step(now)
        return []

    def snapshot(self, joiner: str) -> dict | None:
        if joiner != "ekf":
            return None
        st = self.core.latest
        return {"state": {k: v for k, v in st.to_dict().items() if k not in ("type", "v")}} if st is not None else {}

    def resume(self, snapshots: dict, now: float) -> Resumed:
        api = snapshots.get("api", {})
        if not api.get("mode"):
            return Resumed("the api knew no mode: MANUAL", fresh=True)
        try:
            text = self.core.resume(str(api["mode"]), api.get("target", []), api.get("gains", {}))
        except DroneholdError as exc:
            return Resumed(f"the api's record is unusable ({exc}): MANUAL", fresh=True)
        return Resumed(text + " from the api")

    def info(self) -> dict:
        return self.core.info()
