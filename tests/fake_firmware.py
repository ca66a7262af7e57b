"""The AT-command side of the drone's firmware that the link tests need, in one
place: CONFIG is acknowledged (COMMAND_ACK set) and stored, CTRL 5 clears the
acknowledgement, configuring navdata_demo ends bootstrap, COMWDG clears the
watchdog bit, REF with the emergency bit sets EMERGENCY. Used by the socketless
ToyDrone (tests/test_link_core.py) and the loopback PeerDrone (tests/test_link_io.py);
the real simulator's firmware is dronehold/sim/firmware.py."""

from dronehold.protocol import at, navdata as nd

S = nd.StateBits


class FakeFirmware:
    def __init__(self, state: int = S.NAVDATA_BOOTSTRAP) -> None:
        self.state = state
        self.config: dict[str, str] = {}

    def apply(self, command: at.AtCommand) -> None:
        if command.name == "CONFIG":
            self.config[command.args[0]] = command.args[1]
            self.state |= S.COMMAND_ACK
            if command.args[0] == "general:navdata_demo":
                self.state &= ~S.NAVDATA_BOOTSTRAP
        elif command.name == "CTRL" and command.args[0] == 5:
            self.state &= ~S.COMMAND_ACK
        elif command.name == "COMWDG":
            self.state &= ~S.COM_WATCHDOG
        elif command.name == "REF" and command.int_arg(0) & at.REF_EMERGENCY_BIT:
            self.state |= S.EMERGENCY

    def packet(self, seq: int, demo: bytes) -> bytes:
        """A bootstrap packet until navdata_demo is configured, then one with the demo option."""
        if self.state & S.NAVDATA_BOOTSTRAP:
            return nd.bootstrap_packet(self.state, seq)
        return nd.build_packet(self.state, seq, 1, [(nd.Tag.DEMO, demo)])
