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
"""

from __future__ import annotations

import importlib
from typing import ClassVar

from dronehold.config import Settings
from dronehold.errors import DroneholdError
from dronehold.messages import Message


class Stage:
    name: ClassVar[str] = ""
    inputs: ClassVar[tuple[type[Message], ...]] = ()
    # inputs of which only the newest matters (the process runtime CONFLATEs them)
    latest_only: ClassVar[tuple[type[Message], ...]] = ()
    tick_hz: ClassVar[float] = 0.0

    def __init__(self, settings: Settings) -> None:
        self.settings = settings

    def handle(self, msg: Message) -> list[Message]:
        return []

    def tick(self, now: float) -> list[Message]:
        return []

    def info(self) -> dict:
        """Stage-specific figures for heartbeats and `dronehold status`."""
        return {}

    def close(self) -> None:
        """Release resources; save what must survive (e.g. the map)."""


def load_class(path: str) -> type:
    """'package.module:Class' -> the class, with a clear error if it is missing
    (both runtimes build their stages from such paths)."""
    module, _, name = path.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise DroneholdError(f"cannot load {path}: {exc}") from None
