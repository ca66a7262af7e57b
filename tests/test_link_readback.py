"""Config read-back (TCP 5559): the dump parser and comparison, LinkCore asking
for the dump after the handshake and reporting verified / mismatch /
unavailable, and LinkIO reading it from the real simulator server."""

import threading
import time

from dronehold.config import Settings
from dronehold.link.core import READBACK_MAX_TRIES, READBACK_RETRY_S, LinkCore
from dronehold.link.readback import ConfigDump, compare, parse_dump, same_value
from dronehold.messages import Event, LinkBytes
from dronehold.protocol import at
from test_link_core import ToyDrone, commands_of, run_handshake


def test_dump_in_any_chunking_and_values_in_the_drones_formats():
    text = b"general:num_version_soft = 2.4.8\ncontrol:euler_angle_max = 2.0999999e-01\n" \
           b"general:navdata_demo = FALSE\nnot a config line\n\0control:outdoor = TRUE\n"
    for size in (1, 7, len(text)):
        dump = ConfigDump()
        got = [r for i in range(0, len(text), size) if (r := dump.feed(text[i:i + size])) is not None]
        assert got == [{"general:num_version_soft": "2.4.8", "control:euler_angle_max": "2.0999999e-01",
                        "general:navdata_demo": "FALSE"}]
    assert same_value("0.21", "2.0999999e-01") and same_value("TRUE", "true") and same_value("129", "129")
    assert not same_value("0.21", "0.52") and not same_value("TRUE", "FALSE") and not same_value("0", "x")
    mism, missing = compare([("a:x", "0.21"), ("a:y", "TRUE"), ("a:z", "5")], {"a:x": "0.52", "a:y": "TRUE"})
    assert mism == ["a:x = 0.52 (sent 0.21)"] and missing == ["a:z"]
    assert parse_dump("k = v\n") == {}          # no section: not a config key


def test_an_endless_stream_without_nul_is_dropped_not_kept():
    dump = ConfigDump()
    for _ in range(100):
        assert dump.feed(b"x" * 4096) is None
    assert dump.overflowed and len(dump._buf) < 300 * 1024


def _configured():
    core, drone = LinkCore(Settings()), ToyDrone()
    t = run_handshake(core, drone)
    assert core.ready
    return core, drone, t


def _dump_of(drone, **override):
    values = dict(drone.config, **override)
    return ("".join(f"{k} = {v}\n" for k, v in values.items()) + "\0").encode()


def test_readback_verifies_what_the_handshake_sent():
    core, drone, t = _configured()
    # asked for in the same datagram that finished the handshake
    last = [c.name if c.name != "CTRL" else f"CTRL{c.int_arg(0)}" for c in drone.received[-3:]]
    assert last == [f"CTRL{at.CTRL_GET_CONFIG}", "REF", "PCMD"], last
    dump = _dump_of(drone)
    out = core.on_control(dump[:50], t + 0.01) + core.on_control(dump[50:], t + 0.02)
    assert [m.channel for m in out if isinstance(m, LinkBytes)] == ["control", "control"]
    ev = [m for m in out if isinstance(m, Event)]
    assert [e.name for e in ev] == ["config_verified"] and f"{len(drone.config)} of {len(drone.config)}" in ev[0].text
    assert core.stats()["config_readback"] == "verified"
    # no more requests once verified
    later = commands_of(core.datagrams_due(t + 3 * READBACK_RETRY_S))
    assert not [c for c in later if c.name == "CTRL"]


def test_readback_reports_a_value_the_drone_does_not_hold():
    core, drone, t = _configured()
    core.datagrams_due(t)
    out = core.on_control(_dump_of(drone, **{"control:euler_angle_max": "5.2000000e-01"}), t + 0.05)
    ev = [m for m in out if isinstance(m, Event)]
    assert [(e.name, e.severity) for e in ev] == [("config_mismatch", "error")]
    assert "control:euler_angle_max = 5.2000000e-01 (sent 0.21)" in ev[0].text
    assert core.stats()["config_mismatches"] == ["control:euler_angle_max = 5.2000000e-01 (sent 0.21)"]


def test_readback_is_retried_then_reported_unavailable_and_the_link_goes_on():
    core, drone, t = _configured()
    requests = 1                                   # the first went out with the handshake's last datagram
    for i in range(int((READBACK_MAX_TRIES + 1) * READBACK_RETRY_S / 0.03) + 5):
        requests += sum(c.name == "CTRL" and c.int_arg(0) == at.CTRL_GET_CONFIG
                        for c in commands_of(core.datagrams_due(t + 0.03 * i)))
    assert requests == READBACK_MAX_TRIES
    ev = [m for m in core.drain_outputs() if isinstance(m, Event) and m.name == "config_readback"]
    assert len(ev) == 1 and "not verified" in ev[0].text
    assert core.stats()["config_readback"] == "unavailable" and core.ready


def test_a_dump_before_the_handshake_is_recorded_but_not_judged():
    core = LinkCore(Settings())
    out = core.on_control(b"control:outdoor = TRUE\n\0", 0.1)
    assert [type(m).__name__ for m in out] == ["LinkBytes"] and core.stats()["config_readback"] == "off"


def test_link_io_reads_back_the_simulators_configuration():
    from dronehold.link.io import LinkIO
    from dronehold.sim.core import SimDrone
    from dronehold.sim.scene import Scene
    from dronehold.sim.server import SimServer

    scene = Scene(light=0.6)
    scene.add_room((6.0, 6.0, 3.0), floor="wood", walls="posters")
    srv = SimServer(SimDrone(scene, Settings(), seed=1, video=False), at_port=0, navdata_port=0, video_port=0,
                    control_port=0)
    th = threading.Thread(target=srv.serve, daemon=True)
    th.start()
    p = srv.ports
    s = Settings().replace(drone={"host": "127.0.0.1", "at_port": p["at"], "navdata_port": p["navdata"],
                                  "video_port": p["video"], "control_port": p["control"]})
    link = LinkIO(s)
    events = []
    try:
        link.start()
        end = time.monotonic() + 20.0
        while time.monotonic() < end and link.stats()["config_readback"] not in ("verified", "mismatch", "unavailable"):
            events += [m for m in link.poll(0.1) if isinstance(m, Event)]
        st = link.stats()
    finally:
        link.stop()
        srv.stop()
        th.join(5)
        srv.close()
    assert st["ready"] and st["config_readback"] == "verified", (st["config_readback"], [e.text for e in events])
    print(f"\n[readback] {[e.text for e in events + [m for m in link.poll(0) if isinstance(m, Event)] if 'config' in e.name]}")
