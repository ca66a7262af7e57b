"""The AR.Drone 2 wire protocol, both directions: AT commands (`at`), navdata
packets (`navdata`) and PaVE video records (`pave`). Pure codecs, no sockets:
the link (`dronehold.link`) uses them as a client, the simulated drone
(`dronehold.sim`) as the drone. Malformed bytes raise `ProtocolError`."""
