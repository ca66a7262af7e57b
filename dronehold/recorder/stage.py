"""The recorder stage: writes every flight's link-boundary inputs to an MCAP file.

Recorded: raw navdata datagrams, PaVE records and AT datagrams (`LinkBytes`),
operator requests, plus the pipeline's outputs (commands, states, visual poses,
events) so a replay can be compared with what the flight computed, the API's
map summaries (`MapView`, ≤ 2 Hz: the map for `log export --foxglove`), and the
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

Restart as resume (docs/restart.md): a restarted recorder asks the api which
file its predecessor wrote (`resume_from`) and goes on in the numbered next
one (`flight-….mcap` -> `flight-….part2.mcap` -> `….part3.mcap`), whose first
message is the Event "recording_gap" naming the previous part and the gap.
"""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path

from dronehold import messages as m
from dronehold.config import Settings
from dronehold.errors import ConfigError, DroneholdError
from dronehold.recorder.mcapfile import RecordingWriter, recording_path, rotate
from dronehold.transport.endpoints import check_local_endpoint
from dronehold.stage import Resumed, Stage

log = logging.getLogger(__name__)

FLUSH_PERIOD_S = 0.5
_PART = re.compile(r"^(?P<stem>.*?)(?:\.part(?P<n>\d+))?\.mcap$")


def next_part(path: Path) -> Path:
    """The file a restarted recorder goes on in: X.mcap -> X.part2.mcap -> X.part3.mcap."""
    m = _PART.match(path.name)
    stem, n = (m.group("stem"), int(m.group("n") or 1)) if m else (path.stem, 1)
    return path.with_name(f"{stem}.part{n + 1}.mcap")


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
              m.Event, m.Truth, m.MapView)
    # the process runtime hands the bus's bytes to handle_encoded (written as they came:
    # no decode, no re-encode) and reads them at the flush tick, not as they come
    deferred = inputs
    passthrough = True
    tick_hz = 1.0 / FLUSH_PERIOD_S
    resume_from = ("api",)

    def __init__(self, settings: Settings, path: str | Path | None = None) -> None:
        super().__init__(settings)
        self.writer: RecordingWriter | None = None
        self.error = ""
        self._pending: list[m.Message] = []
        self._last_flush_t: float | None = None
        self.side_inputs: dict[str, tuple] = {}
        self.truth_count = 0
        # the file goes into the heartbeat once the stage runs (a first message or tick): a restarted
        # recorder, which has neither while it waits for its snapshot, must not make the api forget
        # its predecessor's file
        self._running = False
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
            self._pending.append(m.event(self.name, 0.0, "recorder_no_truth", str(exc), kind="error",
                                         severity="warning"))
            endpoint = ""
        if endpoint:
            self.side_inputs = {endpoint: (m.Truth,)}

    def resume(self, snapshots: dict, now: float) -> Resumed:
        prev = snapshots.get("api", {}).get("path")
        if not prev or self.writer is None:
            return Resumed(f"no previous recording known: writing {self.path or 'nothing'}", fresh=True)
        fresh_file, target = self.writer.path, next_part(Path(prev))
        try:
            self.writer.close()
            fresh_file.unlink(missing_ok=True)      # opened at start, before we knew it is a restart: empty
            self.writer = RecordingWriter(target, self.settings)
        except (OSError, DroneholdError) as exc:
            self._fail(f"cannot go on in {target}: {exc}")
            return Resumed("recording stopped", fresh=True)
        gap_s = now - float(snapshots["api"].get("t", now))
        gap = m.event(self.name, now, "recording_gap",
                      f"recording continues from {Path(prev).name} after a gap of about {gap_s:.1f} s")
        # the part's first message (the bus hears the resume Event); handle hands back what was pending
        self._pending = self.handle(gap)
        return Resumed(f"recording goes on in {target.name} (the previous part is {Path(prev).name}, "
                       f"gap about {gap_s:.1f} s)")

    @property
    def path(self) -> Path | None:
        return self.writer.path if self.writer else None

    def _fail(self, why: str) -> None:
        self.error = why
        log.error("recorder: %s — recording stopped, flight control unaffected", why)
        self._pending.append(m.event(self.name, 0.0, "recorder_failed", why, kind="error", severity="warning"))
        if self.writer is not None:
            try:
                self.writer.close()
            except Exception:  # the file is already broken; closing is best effort
                pass
            self.writer = None

    def handle(self, msg: m.Message) -> list[m.Message]:
        return self._store(msg.TYPE, msg.t, lambda w: w.write(msg))

    def handle_encoded(self, type_name: str, t: float, seq: int, payload: bytes) -> list[m.Message]:
        return self._store(type_name, t, lambda w: w.write_encoded(type_name, t, seq, payload))

    def _store(self, type_name: str, t: float, write) -> list[m.Message]:
        self._running = True
        if self.writer is not None:
            try:
                write(self.writer)
            except OSError as exc:
                self._fail(f"write failed: {exc.strerror or exc}")
            except DroneholdError as exc:
                self._fail(f"cannot encode {type_name}: {exc}")
            else:
                if self._last_flush_t is None:
                    self._last_flush_t = t
                if type_name == m.Truth.TYPE:
                    self.truth_count += 1
        out, self._pending = self._pending, []
        return out

    def tick(self, now: float) -> list[m.Message]:
        self._running = True
        if self.writer is not None:
            try:
                self.writer.flush()
            except OSError as exc:
                self._fail(f"flush failed: {exc.strerror or exc}")
        out, self._pending = self._pending, []
        return out

    def info(self) -> dict:
        w = self.writer
        return {"path": str(w.path) if w and self._running else "", "messages": w.count if w else 0,
                "bytes": w.bytes_in if w else 0, "truth": self.truth_count, "error": self.error}

    def close(self) -> None:
        if self.writer is not None:
            try:
                self.writer.close()
            except OSError as exc:
                log.error("recorder: closing %s failed: %s", self.writer.path, exc)
            self.writer = None
