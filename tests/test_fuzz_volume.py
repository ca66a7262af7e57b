"""A short run of the volume fuzzer (`dronehold bench fuzz`): mutated navdata,
PaVE, AT (parsed and acted on by the simulated firmware), config dumps, bus
messages and operator requests end accepted or rejected with the parser's own
error, never in a crash or a hang. The long run (1e6 per target) is the benchmark."""

import pytest

from dronehold.bench import fuzz
from dronehold.errors import ProtocolError

TARGETS = fuzz.targets()


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_mutated_inputs_never_crash_or_hang(name):
    res = fuzz.fuzz(TARGETS[name], 4000, seed=11)
    assert res.inputs == 4000
    assert res.crashes == 0, res.crash_samples
    assert res.hangs == 0
    assert res.accepted + res.rejected == res.inputs
    if name != "config_dump":          # the dump parser ignores what it cannot read, by design
        assert res.rejected > 0 and res.accepted > 0   # the mutations reach both outcomes


def test_a_parser_bug_is_reported_as_a_crash():
    calls = {"n": 0}

    def buggy(data: bytes):
        calls["n"] += 1
        if len(data) % 7 == 3:
            raise IndexError("off by one")
        if len(data) % 5 == 0:
            raise ProtocolError("bad")

    res = fuzz.fuzz(fuzz.Target("buggy", lambda: [bytes(range(40))], buggy, (ProtocolError,)), 500, seed=2)
    assert calls["n"] == 500
    assert res.crashes > 0 and res.rejected > 0
    assert res.crash_samples[0]["error"].startswith("IndexError")


def test_same_seed_same_inputs():
    a = fuzz.fuzz(TARGETS["navdata"], 500, seed=5)
    b = fuzz.fuzz(TARGETS["navdata"], 500, seed=5)
    assert (a.accepted, a.rejected) == (b.accepted, b.rejected)


def test_a_parser_that_never_returns_is_stopped_and_counted(monkeypatch):
    monkeypatch.setattr(fuzz, "ALARM_S", 0.2)
    monkeypatch.setattr(fuzz, "HANG_S", 0.1)

    def spins(data: bytes):
        if data[:1] == b"\x00":
            while True:
                pass
        raise ProtocolError("bad")

    res = fuzz.fuzz(fuzz.Target("spins", lambda: [b"\x00abc", b"\x01abc"], spins, (ProtocolError,)), 20, seed=3)
    assert res.inputs == 20 and res.hangs > 0 and res.rejected > 0
    assert res.hangs + res.rejected == 20
