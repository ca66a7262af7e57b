"""The recorder stage: writes every flight's link-boundary inputs to an MCAP file.

Recorded: raw navdata datagrams, PaVE records and AT datagrams (`LinkBytes`),
operator requests, plus the pipeline's outputs (commands, states, visual poses,
events) so a replay can be compared with what the flight computed, and the
simulator's `Truth` when there is one: in lockstep the runtime routes it
(`Lockstep(truth_hz=...)`); in the daemon `[recorder] truth_endpoint` names the
simulator's truth PUB (`[sim] truth_endpoint`, set by `dronehold demo`), which
this stage declares as its `side_inputs`: the process runtime subscribes to it
in the recorder's process only, never on the bus, so no pipeline stage sees it.
The truth's t is the host monotonic clock, like the States'. The effective
config and the camera calibration go into the file's metadata.

A recording problem must never stop flight control: a write error (disk full,
unplugged card) is reported once as an Event and the recorder stops writing;
`handle` never raises. The file is flushed every `FLUSH_PERIOD_S`, so a killed
daemon leaves a readable file up to the last flush.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from dronehold import messages as m
from dronehold.config import Settings
from dronehold.errors import ConfigError, DroneholdError
from dronehold.recorder.mcapfile import RecordingWriter, recording_path, rotate
from dronehold.transport.endpoints import check_local_endpoint
from dronehold.stage import Stage

log = logging.getLogger(__name__)

FLUSH_PERIOD_S = 0.5


def truth_endpoint(settings: Settings) -> str:
    """`[recorder] truth_endpoint` checked (ipc or loopback tcp: ground truth never crosses hosts); "" = none.
    ConfigError naming the key otherwise (the daemon calls this at start-up)."""
    endpoint = settings.recorder.truth_endpoint
    if not endpoint:
        return ""
    return check_local_endpoint(endpoint, "recorder.truth_endpoint", "the simulator's truth is read on this host only")


class RecorderStage(Stage):
    name = "recorder"
    inputs = (m.LinkBytes, m.OperatorRequest, m.Command, m.State, m.PredictedState, m.VisualPose,
              m.Event, m.Truth)
    tick_hz = 1.0 / FLUSH_PERIOD_S

    def __init__(self, settings: Settings, path: str | Path | None = None) -> None:
        super().__init__(settings)
        self.writer: RecordingWriter | None = None
        self.error = ""
        self._pending: list[m.Message] = []
        self._last_flush_t: float | None = None
        self.side_inputs: dict[str, tuple] = {}
        self.truth_count = 0
        if not settings.recorder.enabled:
            return
        if path is None:
            stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
            path = recording_path(settings, f"{settings.application.replay_file}-{stamp}")
        path = Path(path)
        try:
            removed = rotate(path.parent, settings.recorder.keep - 1, settings.recorder.max_total_mb) if path.parent.is_dir() else []
            for r in removed:
                log.info("recorder: rotated out old recording %s", r)
            self.writer = RecordingWriter(path, settings)
            log.info("recorder: writing %s", path)
        except DroneholdError as exc:
            self._fail(str(exc))
            return
        try:
            endpoint = truth_endpoint(settings)
        except ConfigError as exc:     # recording goes on without truth
            log.error("recorder: %s — recording without ground truth", exc)
            self._pending.append(m.Event(source=self.name, kind="error", name="recorder_no_truth",
                                         text=str(exc), severity="warning"))
            endpoint = ""
        if endpoint:
            self.side_inputs = {endpoint: (m.Truth,)}

    @property
    def path(self) -> Path | None:
        return self.writer.path if self.writer else None

    def _fail(self, why: str) -> None:
        self.error = why
        log.error("recorder: %s — recording stopped, flight control unaffected", why)
        self._pending.append(m.Event(source=self.name, kind="error", name="recorder_failed",
                                     text=why, severity="warning"))
        if self.writer is not None:
            try:
                self.writer.close()
            except Exception:  # the file is already broken; closing is best effort
                pass
            self.writer = None

    def handle(self, msg: m.Message) -> list[m.Message]:
        if self.writer is not None:
            try:
                self.writer.write(msg)
            except OSError as exc:
                self._fail(f"write failed: {exc.strerror or exc}")
            except DroneholdError as exc:
                self._fail(f"cannot encode {msg.TYPE}: {exc}")
            else:
                if self._last_flush_t is None:
                    self._last_flush_t = msg.t
                if isinstance(msg, m.Truth):
                    self.truth_count += 1
        out, self._pending = self._pending, []
        return out

    def tick(self, now: float) -> list[m.Message]:
        if self.writer is not None:
            try:
                self.writer.flush()
            except OSError as exc:
                self._fail(f"flush failed: {exc.strerror or exc}")
        out, self._pending = self._pending, []
        return out

    def info(self) -> dict:
        w = self.writer
        return {"path": str(w.path) if w else "", "messages": w.count if w else 0,
                "bytes": w.bytes_in if w else 0, "truth": self.truth_count, "error": self.error}

    def close(self) -> None:
        if self.writer is not None:
            try:
                self.writer.close()
            except OSError as exc:
                log.error("recorder: closing %s failed: %s", self.writer.path, exc)
            self.writer = None
