"""A minimal scripted AR.Drone client for driving a lockstep `SimDrone`.

`Pilot(drone)` plays the client side with the project's own protocol codecs
(`dronehold.protocol.at.AtEncoder`, `navdata.parse`): navdata init, the config
handshake, and AT*REF + AT*PCMD every 30 ms like a real client. Tests and the
simulator benchmark use it to fly the drone without sockets:

    p = Pilot(drone); p.configure(navdata_demo=True)
    p.takeoff(); p.fly(4.0)                        # hover (PCMD flag 0)
    p.fly(1.0, pitch=-0.3)                         # forward
    p.land(); p.fly(3.0)

It is not the daemon's link (that one lives in `dronehold.link`); it only
exercises the simulator.
"""

from __future__ import annotations

from dronehold.protocol import at, navdata
from dronehold.protocol.navdata import NavdataPacket
from dronehold.sim.core import Outgoing, SimDrone

SEND_PERIOD_S = 0.03


class Pilot:
    def __init__(self, drone: SimDrone) -> None:
        self.drone = drone
        self.enc = at.AtEncoder()
        self.t = drone.time
        self.takeoff_level = False
        self.navdata: list[tuple[float, NavdataPacket]] = []   # (arrival time, packet)
        self.raw_navdata: list[bytes] = []
        self.video: list[Outgoing] = []
        self.control: list[bytes] = []
        self.drone.receive_navdata_init(self.t)

    def send(self, *commands: str) -> None:
        for dg in at.pack_datagrams(list(commands)):
            self.drone.receive_at(dg, self.t)

    def _collect(self) -> None:
        for out in self.drone.take_outgoing(self.t):
            if out.channel == "navdata":
                self.raw_navdata.append(out.data)
                self.navdata.append((out.t_deliver, navdata.parse(out.data)))
            elif out.channel == "video":
                self.video.append(out)
            else:
                self.control.append(out.data)

    def wait(self, seconds: float) -> None:
        """Let time pass without sending anything."""
        self.t += seconds
        self._collect()

    def fly(self, seconds: float, roll: float = 0.0, pitch: float = 0.0, gaz: float = 0.0, yaw: float = 0.0,
            hover: bool | None = None) -> None:
        """Send REF + PCMD every 30 ms for `seconds`; all-zero values mean PCMD flag 0 (hover)
        unless hover=False."""
        if hover is None:
            hover = roll == pitch == gaz == yaw == 0.0
        flag = 0 if hover else at.PCMD_PROGRESSIVE
        end = self.t + seconds
        while self.t < end - 1e-9:
            self.t = min(end, self.t + SEND_PERIOD_S)
            self.send(self.enc.ref(self.takeoff_level), self.enc.pcmd(flag, roll, pitch, gaz, yaw))
            self._collect()

    def configure(self, navdata_demo: bool = True, timeout_s: float = 1.0) -> None:
        """CONFIG general:navdata_demo, wait for the ACK bit, CTRL 5 until it clears."""
        self.send(self.enc.config("general:navdata_demo", "TRUE" if navdata_demo else "FALSE"))
        for want_ack in (True, False):
            end = self.t + timeout_s
            while self.t < end:
                if want_ack is False:
                    self.send(self.enc.ctrl(at.CTRL_ACK))
                self.wait(SEND_PERIOD_S)
                if self.navdata and bool(self.navdata[-1][1].state & navdata.StateBits.COMMAND_ACK) == want_ack:
                    break

    def takeoff(self) -> None:
        self.takeoff_level = True

    def land(self) -> None:
        self.takeoff_level = False

    def last_demo(self):
        for _, p in reversed(self.navdata):
            if p.demo is not None:
                return p.demo
        return None
