"""The shape every pipeline stage has: a plain class, no sockets, no wall clock.

A stage declares the message types it consumes (`inputs`), turns each into zero
or more output messages in `handle(msg)`, and may do periodic work in
`tick(now)` at `tick_hz`. Time comes only from messages and from `now`; the two
runtimes drive the same classes:

- `dronehold.runtime.lockstep` — all stages in one process on the simulator's
  clock (deterministic; tests, benchmarks, fast replay);
- `dronehold.runtime.process` — one OS process per stage, ZeroMQ between them,
  supervised by the daemon.

A stage never lets a bad message kill it: the runtime catches `DroneholdError`
from `handle`, counts it (Heartbeat.dropped) and goes on.

The protocol is declared here and the runtimes call it directly (no probing):
`name`, `inputs`, `latest_only`, `deferred` (inputs that never wake the stage in
the process runtime), `tick_hz`, `side_inputs` (PUB endpoints outside the bus,
process runtime only), `handle`, `tick`, `info`, `close`, the
pass-through pair (`passthrough`, `handle_encoded`: a stage that only stores
its inputs gets the bus's msgpack bytes undecoded in the process runtime), and
the restart-as-resume pair (docs/restart.md):

- `resume_from`: the stages whose `Snapshot` a restarted instance waits for;
- `snapshot(joiner)`: what this stage gives a restarted `joiner` (a msgpack-able
  dict, {} when it has nothing yet; None: not a source for that stage);
- `resume(snapshots, now)`: called once on a restarted instance, before any
  input, with the snapshots that came within RESUME_WAIT_S (some may be
  missing); returns a `Resumed`, which the runtime announces as one Event.

The link's core is a Stage too (`LinkStage`): its inputs from the drone are
bytes, fed by the runtime's drone side, and it sends AT datagrams when asked.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, ClassVar

from dronehold.config import Settings
from dronehold.errors import DroneholdError
from dronehold.messages import Event, Message, event

RESUME_WAIT_S = 1.0         # a restarted stage waits this long for its snapshots, then starts as it can
JOIN_REPEAT_S = 0.2         # StageJoined is repeated this often meanwhile (a new SUB may miss the first)


@dataclass
class Resumed:
    """What a restarted stage resumed from: `text` for its Event; `fresh` when it
    had nothing to resume from and started as on a first start; `out` messages
    to publish at once (e.g. the mapper's whole map for the tracker)."""
    text: str
    fresh: bool = False
    out: list[Message] = field(default_factory=list)


class Stage:
    name: ClassVar[str] = ""
    inputs: ClassVar[tuple[type[Message], ...]] = ()
    # inputs of which only the newest matters (the process runtime CONFLATEs them)
    latest_only: ClassVar[tuple[type[Message], ...]] = ()
    # inputs that need not wake the stage (the process runtime reads what queued of
    # them when the stage runs anyway: before the inputs of a wake-up, before a tick;
    # of a latest-only one the newest). Lockstep delivers them as any input.
    deferred: ClassVar[tuple[type[Message], ...]] = ()
    tick_hz: float = 0.0
    # stages whose Snapshot a restarted instance of this one waits for (resume)
    resume_from: ClassVar[tuple[str, ...]] = ()
    # {PUB endpoint: message classes} read outside the bus (process runtime)
    side_inputs: dict[str, tuple[type[Message], ...]] = {}

    def __init__(self, settings: Settings) -> None:
        self.settings = settings

    def handle(self, msg: Message) -> list[Message]:
        return []

    # a stage that only stores or forwards its bus inputs: the process runtime hands
    # them to handle_encoded undecoded (the payload is `messages.encode(msg)`, checked
    # for its version, type, t and seq only); lockstep calls handle as for any stage
    passthrough: ClassVar[bool] = False

    def handle_encoded(self, type_name: str, t: float, seq: int, payload: bytes) -> list[Message]:
        raise NotImplementedError(f"{self.name} is not a pass-through stage")

    def tick(self, now: float) -> list[Message]:
        return []

    def info(self) -> dict:
        """Stage-specific figures for heartbeats and `dronehold status`."""
        return {}

    def close(self) -> None:
        """Release resources; save what must survive (e.g. the map)."""

    def snapshot(self, joiner: str) -> dict[str, Any] | None:
        """What a restarted stage `joiner` needs from this one ({} = nothing yet);
        None: this stage is not one of its sources."""
        return None

    def resume(self, snapshots: dict[str, dict[str, Any]], now: float) -> Resumed:
        """A restarted instance takes up where the killed one was (see the module
        docstring). The default: nothing to resume, a fresh start."""
        return Resumed("nothing to resume: started fresh", fresh=True)


class LinkStage(Stage):
    """The link's shape (`dronehold.link.core.LinkCore`): drone bytes in through
    `on_navdata` / `on_video` / `on_control`, Commands and OperatorRequests in
    through `on_message` (`now` = when they reached the link, None = stamp at the
    next send), AT datagrams out of `datagrams_due(now)`, everything else it
    produces out of `drain_outputs()`. `urgent` asks the runtime to send at once
    (not sooner than `urgent_gap_s` after the previous send); `latency` is the
    core's own latency meter, or None (the process runtime meters at hand-off)."""
    name: ClassVar[str] = "link"
    latency: Any = None
    urgent: bool = False
    urgent_gap_s: float = 0.0

    def on_navdata(self, data: bytes, t_arrival: float) -> list[Message]:
        return []

    def on_video(self, data: bytes, t_arrival: float) -> list[Message]:
        return []

    def on_control(self, data: bytes, t_arrival: float) -> list[Message]:
        return []

    def on_message(self, msg: Message, now: float | None = None) -> list[Message]:
        return []

    def handle(self, msg: Message) -> list[Message]:
        return self.on_message(msg)

    def datagrams_due(self, now: float) -> list[bytes]:
        return []

    def drain_outputs(self) -> list[Message]:
        return []

    def stats(self) -> dict:
        return {}


def resume_event(stage: str, resumed: Resumed, t: float, missing: tuple[str, ...] = ()) -> Event:
    """The one Event a restarted stage publishes: what it resumed from, or that it
    could not (no snapshot from `missing` within RESUME_WAIT_S) and started fresh."""
    text = resumed.text
    if missing:
        text += f" (no snapshot from {', '.join(missing)} within {RESUME_WAIT_S:g} s)"
    return event(stage, t, "fresh_start" if resumed.fresh else "resumed", f"{stage} restarted: {text}", kind="resume",
                 severity="warning" if resumed.fresh else "info")


def load_class(path: str) -> type:
    """'package.module:Class' -> the class, with a clear error if it is missing
    (both runtimes build their stages from such paths)."""
    module, _, name = path.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise DroneholdError(f"cannot load {path}: {exc}") from None
