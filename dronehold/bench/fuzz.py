"""`dronehold bench fuzz`: mutated inputs at volume for every parser that takes bytes from outside.

    dronehold bench fuzz [--target NAME ...] [--inputs N] [--seed S] [--json]

Targets: the navdata parser and the PaVE framer (the drone's or anyone's UDP/TCP
bytes reaching the link), the simulator's AT parser and firmware (any client's
datagrams), the config dump (TCP 5559), msgpack messages (the bus) and the
operator API (a request as it arrives on the ROUTER, decoded and handled by the
ApiStage). Each input is a valid one from a corpus of real and built packets,
mutated by one to four operations (bit flips, boundary integers, inserted,
deleted, duplicated or spliced ranges, truncation): such inputs get past the
first length check far more often than random bytes, which a parser rejects at
once.

Every input ends one of three ways: accepted, rejected with the parser's own
error (ProtocolError, MessageError; the PaVE framer's resynchronisation past
garbage: counted, as the daemon counts them), or a
crash (any other exception: the harness keeps the first input of each kind).
An input that takes more than HANG_S of CPU is a hang (a CPU-time timer,
SIGPROF, ends a parser that never returns; CPU time, because on a busy machine
the wall clock also counts the time the scheduler gave to others). Deterministic for a seed; ~1e6 inputs per target is a long
run (minutes), the test suite runs a few thousand.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from dronehold import config, messages
from dronehold.errors import MessageError, ProtocolError

HANG_S = 1.0          # an input that takes more CPU time is a hang (the parsers take microseconds)
ALARM_S = 5.0         # ... and one that takes this much is stopped
BOUNDARY_INTS = (0, 1, 0x7F, 0x80, 0xFF, 0xFFFF, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0xFFFFFFFFFFFFFFFF)
SHARED_CAPTURES = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ardrone2"


@dataclass
class Target:
    name: str
    corpus: Callable[[], list[bytes]]
    run: Callable[[bytes], object]
    rejects: tuple[type[BaseException], ...]


@dataclass
class Result:
    target: str
    inputs: int = 0
    accepted: int = 0
    rejected: int = 0
    crashes: int = 0
    hangs: int = 0
    max_ms: float = 0.0
    wall_s: float = 0.0
    crash_samples: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["inputs_per_s"] = round(self.inputs / self.wall_s) if self.wall_s > 0 else 0
        d["max_ms"] = round(self.max_ms, 3)
        d["wall_s"] = round(self.wall_s, 2)
        return d


def mutate(data: bytes, rng: random.Random, corpus: list[bytes]) -> bytes:
    buf = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(7)
        n = len(buf)
        if op == 0 and n:                                   # flip one bit
            i = rng.randrange(n)
            buf[i] ^= 1 << rng.randrange(8)
        elif op == 1 and n >= 1:                            # a boundary integer, little-endian, 1/2/4/8 bytes
            size = rng.choice((1, 2, 4, 8))
            i = rng.randrange(max(1, n - size + 1))
            value = rng.choice(BOUNDARY_INTS) & ((1 << (8 * size)) - 1)
            buf[i:i + size] = value.to_bytes(size, "little")
        elif op == 2:                                       # insert random bytes
            i = rng.randrange(n + 1)
            buf[i:i] = rng.randbytes(rng.randint(1, 16))
        elif op == 3 and n:                                 # delete a range
            i = rng.randrange(n)
            del buf[i:i + rng.randint(1, 32)]
        elif op == 4 and n:                                 # duplicate a range
            i = rng.randrange(n)
            chunk = buf[i:i + rng.randint(1, 64)]
            j = rng.randrange(len(buf) + 1)
            buf[j:j] = chunk
        elif op == 5 and n:                                 # truncate
            del buf[rng.randrange(n):]
        else:                                               # splice with another corpus entry
            other = rng.choice(corpus)
            i, j = rng.randrange(len(buf) + 1), rng.randrange(len(other) + 1)
            buf = buf[:i] + other[j:]
    return bytes(buf)


# ------------------------------------------------------------------ corpora and targets

def _navdata_corpus() -> list[bytes]:
    from dronehold.protocol import navdata as nd
    demo = nd.demo_option(4 << 16, 80, 1200.0, -800.0, 45000.0, 950, 120.0, -40.0, 0.0)
    out = [nd.bootstrap_packet(0x800, 1),
           nd.build_packet(0x1, 7, 1, [(nd.Tag.DEMO, demo)]),
           nd.build_packet(0x1, 8, 1, nd.full_mode_options(demo, time=nd.time_option(12.5),
                                                             altitude=nd.altitude_option(950, 10.0),
                                                             magneto=nd.magneto_option(30.0),
                                                             wind=nd.wind_option(1.2)))]
    real = SHARED_CAPTURES / "navdata-full.bin"
    if real.is_file():
        out.append(real.read_bytes())
    return out


def _pave_corpus() -> list[bytes]:
    from dronehold.protocol import pave
    payload = bytes(range(256)) * 4
    out = [pave.build_header(len(payload), 1, 40, pave.FRAME_I) + payload,
           pave.build_header(100, 2, 73) + payload[:100] + pave.build_header(50, 3, 106) + payload[:50]]
    real = SHARED_CAPTURES / "video-pave64.bin"
    if real.is_file():
        out.append(real.read_bytes()[:20000])
    return out


class Resynchronised(Exception):
    """A stream parser skipped garbage to find its next record: its way of rejecting."""


def _run_pave(data: bytes) -> object:
    from dronehold.protocol import pave
    framer = pave.PaveFramer()
    half = len(data) // 2                 # two reads: the framer's buffering is exercised too
    records = framer.feed(data[:half]) + framer.feed(data[half:])
    if framer.resyncs:
        raise Resynchronised(f"{framer.discarded_bytes} bytes skipped")
    return records


def _at_corpus() -> list[bytes]:
    from dronehold.protocol.at import AtEncoder
    enc = AtEncoder()
    cmds = [enc.ref(True), enc.pcmd(1, 0.1, -0.2, 0.05, 0.0), enc.pcmd_mag(1, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0),
            enc.ftrim(), enc.calib(0), enc.config("general:navdata_demo", "TRUE"),
            enc.config_ids("ad1efdac", "992f7f4f", "510acf97"), enc.ctrl(4), enc.comwdg(), enc.ref(False, True)]
    return [c.encode("ascii") for c in cmds] + ["".join(cmds).encode("ascii")]


def _at_target() -> Callable[[bytes], object]:
    from dronehold.protocol.at import parse_datagram
    from dronehold.sim.firmware import Firmware
    fw = Firmware(config.Settings())
    clock = [0.0]

    def run(data: bytes) -> object:
        clock[0] += 0.03
        cmds = parse_datagram(data)
        for cmd in cmds:               # the simulated drone acts on what it parsed
            fw.handle(cmd, clock[0])
        return cmds
    return run


def _dump_corpus() -> list[bytes]:
    from dronehold.sim.firmware import Firmware
    return [Firmware(config.Settings()).config_text()]


def _run_dump(data: bytes) -> object:
    from dronehold.link.readback import ConfigDump
    dump = ConfigDump()
    half = len(data) // 2
    return dump.feed(data[:half]), dump.feed(data[half:])


def _messages_corpus() -> list[bytes]:
    """One message of every registered type (defaults), and a few with values."""
    m = messages
    samples = [cls() for cls in m.message_types().values()]
    samples += [m.Navdata(t=1.0, seq=3, roll_deg=1.0, pitch_deg=-2.0, yaw_deg=30.0, altitude_m=1.0, vx_m_s=0.1,
                          battery_pct=80),
                m.OperatorRequest(t=2.0, action="goto", args={"x": 1.0, "y": 0.5, "z": 1.2, "yaw_deg": 0.0}),
                m.Event(t=4.0, kind="failsafe", name="vision_lost", text="x")]
    return [m.encode(s) for s in samples]


def _api_corpus() -> list[bytes]:
    reqs = [("takeoff", {}), ("land", {}), ("emergency", {}), ("hold", {"on": True}),
            ("goto", {"x": 1.0, "y": 0.0, "z": 1.0, "yaw_deg": 0.0}),
            ("teleop", {"roll": 0.1, "pitch": 0.0, "gaz": 0.0, "yaw": 0.0}),
            ("set_gains", {"axis": "xy", "pid": [1.0, 0.1, 0.5]}), ("keyframe", {}), ("status", {})]
    return [messages.encode(messages.OperatorRequest(t=1.0, action=a, args=args)) for a, args in reqs]


def _api_target() -> Callable[[bytes], object]:
    from dronehold.api.stage import ApiStage
    stage = ApiStage(config.Settings())

    def run(data: bytes) -> object:
        msg = messages.decode(data)              # what the server does with a ROUTER frame
        if isinstance(msg, messages.OperatorRequest):
            replies = stage.handle(msg)
            if not any(isinstance(r, messages.OperatorReply) for r in replies):
                raise AssertionError(f"no reply to {msg.action!r}")
            return replies
        return None
    return run


def targets() -> dict[str, Target]:
    from dronehold.protocol import navdata as nd
    return {
        "navdata": Target("navdata", _navdata_corpus, nd.parse, (ProtocolError,)),
        "pave": Target("pave", _pave_corpus, _run_pave, (ProtocolError, Resynchronised)),
        "at": Target("at", _at_corpus, _at_target(), (ProtocolError,)),
        "config_dump": Target("config_dump", _dump_corpus, _run_dump, (ProtocolError,)),
        "messages": Target("messages", _messages_corpus, messages.decode, (MessageError,)),
        "api": Target("api", _api_corpus, _api_target(), (MessageError,)),
    }


# ------------------------------------------------------------------ the loop

class _Alarm(Exception):
    pass


def fuzz(target: Target, inputs: int, seed: int = 1, progress: Callable[[int], None] | None = None) -> Result:
    rng = random.Random(f"{seed}:{target.name}")
    corpus = [c for c in target.corpus() if c]
    if not corpus:
        raise ValueError(f"{target.name}: empty corpus")
    res = Result(target.name)
    seen: set[tuple[str, str]] = set()

    def alarm(*_):
        raise _Alarm()
    old = signal.signal(signal.SIGPROF, alarm) if hasattr(signal, "SIGPROF") else None
    wall0 = time.perf_counter()
    try:
        for k in range(inputs):
            data = mutate(rng.choice(corpus), rng, corpus)
            t0 = time.thread_time()
            if old is not None:
                signal.setitimer(signal.ITIMER_PROF, ALARM_S)
            try:
                target.run(data)
                res.accepted += 1
            except target.rejects:
                res.rejected += 1
            except _Alarm:
                pass                     # counted below: its CPU time is over HANG_S
            except Exception as exc:     # anything else is a bug in the parser
                res.crashes += 1
                where = traceback.extract_tb(exc.__traceback__)[-1]
                key = (type(exc).__name__, f"{Path(where.filename).name}:{where.lineno}")
                if key not in seen and len(res.crash_samples) < 10:
                    seen.add(key)
                    res.crash_samples.append({"error": f"{key[0]}: {exc}"[:200], "at": key[1], "input_hex": data[:256].hex()})
            finally:
                if old is not None:
                    signal.setitimer(signal.ITIMER_PROF, 0.0)
            dt = time.thread_time() - t0
            res.max_ms = max(res.max_ms, dt * 1e3)
            if dt > HANG_S:
                res.hangs += 1
            res.inputs += 1
            if progress is not None and k % 10000 == 0:
                progress(k)
    finally:
        if old is not None:
            signal.signal(signal.SIGPROF, old)
    res.wall_s = time.perf_counter() - wall0
    return res


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold bench fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", action="append", default=[], help="one of the targets (repeatable; default all)")
    ap.add_argument("--inputs", type=int, default=100_000, help="mutated inputs per target (default 100000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    table = targets()
    names = args.target or list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        print(f"dronehold bench fuzz: unknown target {unknown[0]!r} (one of {', '.join(table)})", file=sys.stderr)
        return 2
    results = []
    for name in names:
        tty = sys.stderr.isatty() and not args.json
        prog = (lambda k, n=name: sys.stderr.write(f"\r{n}: {k}/{args.inputs}")) if tty else None
        res = fuzz(table[name], args.inputs, args.seed, prog)
        if tty:
            sys.stderr.write("\r")
        results.append(res.to_dict())
        if not args.json:
            print(f"{name:<12} {res.inputs:>9} inputs  accepted {res.accepted:>8}  rejected {res.rejected:>8}  "
                  f"crashes {res.crashes}  hangs {res.hangs}  max {res.max_ms:7.2f} ms  "
                  f"{res.inputs / max(res.wall_s, 1e-9):8.0f}/s", flush=True)
            for c in res.crash_samples:
                print(f"    crash {c['error']} at {c['at']}  input {c['input_hex'][:80]}...")
    if args.json:
        print(json.dumps({"seed": args.seed, "targets": results}, indent=2))
    return 1 if any(r["crashes"] or r["hangs"] for r in results) else 0
