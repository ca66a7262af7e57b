"""Recordings as MCAP files: what the recorder writes and what replay and the log
tools read.

Why MCAP: it is the log container robotics tools read (Foxglove, `mcap` CLI,
rosbag2's storage plugin), append-only with small chunks, so a crash loses only
the unflushed tail. Each dronehold message type is one MCAP channel (topic =
message TYPE, e.g. "link_bytes", "command"), message_encoding "msgpack", the
payload exactly `dronehold.messages.encode(msg)` — the same bytes the stages
exchange. (Foxglove does not decode msgpack channels; `dronehold log export`
turns a recording into TUM/CSV for other tools, or with --foxglove into JSON
channels with Foxglove's schemas: recorder/foxglove.py.)

Metadata records: "dronehold" (software version, schema version, start time),
"config" (the effective settings as TOML), "camera" (the calibration file text).

Log times are nanoseconds of the host monotonic clock (the messages' `t`); the
order in the file is arrival order.

Crash tolerance: `RecordingWriter.flush()` ends the chunk and flushes the file;
the recorder stage calls it every `flush_period_s` (0.5 s), so a `kill -9`
leaves a file readable up to the last flush. `read_messages()` falls back to the
non-seeking reader, which recovers every complete chunk of such a file.
"""

from __future__ import annotations


import os
from collections.abc import Iterator
from pathlib import Path

from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, IndexType, Writer

from dronehold import __version__, config, messages
from dronehold.camera import calibration_toml, camera_from_settings_or_file
from dronehold.errors import DroneholdError, MessageError

MESSAGE_ENCODING = "msgpack"
PROFILE = "dronehold"


class RecordingError(DroneholdError):
    """A recording that cannot be written or read."""


class RecordingWriter:
    """Appends dronehold messages to an MCAP file, one channel per message type."""

    def __init__(self, path: str | os.PathLike, settings: config.Settings, chunk_size: int | None = None,
                 extra_metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create recording: {exc.strerror}") from None
        try:        # the header (metadata: the whole configuration) can fill a disk before the first message
            # no message indexes: the writer keeps every chunk's index in memory for the summary, and with
            # them that is 1.7 kB a chunk (1.2 MB a minute of flight), without 0.5 kB; every chunk holds
            # every busy topic anyway, so a topic's read scans the same chunks
            self._writer = Writer(self._file, chunk_size=chunk_size or settings.recorder.chunk_size,
                                  compression=CompressionType.ZSTD, index_types=IndexType.ALL & ~IndexType.MESSAGE)
            self._writer.start(profile=PROFILE, library=f"dronehold {__version__}")
            self._channels: dict[str, int] = {}
            self.count = 0
            self.bytes_in = 0
            meta = {"version": __version__, "schema_version": str(messages.SCHEMA_VERSION)}
            meta.update(extra_metadata or {})
            self._writer.add_metadata("dronehold", meta)
            self._writer.add_metadata("config", {"toml": config.render_toml(settings)})
            try:
                cam_text = calibration_toml(camera_from_settings_or_file(settings))
            except DroneholdError as exc:
                cam_text = f"# calibration unavailable: {exc}\n"
            self._writer.add_metadata("camera", {"toml": cam_text})
            self.flush()
        except OSError as exc:
            try:
                self._file.close()
            except OSError:  # the same error again while flushing the buffer
                pass
            raise RecordingError(f"{self.path}: cannot write recording: {exc.strerror}") from None

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=0)
            self._channels[topic] = cid
        return cid

    def write(self, msg: messages.Message) -> None:
        self.write_encoded(msg.TYPE, msg.t, msg.seq, messages.encode(msg))

    def write_encoded(self, type_name: str, t: float, seq: int, data: bytes) -> None:
        """One message already encoded (`messages.encode`: the bus payload as it came)."""
        log_ns = max(0, int(round(t * 1e9)))
        self._writer.add_message(self._channel(type_name), log_time=log_ns, data=data,
                                 publish_time=log_ns, sequence=seq & 0xFFFFFFFF)
        self.count += 1
        self.bytes_in += len(data)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        try:
            self._writer.finish()
        finally:
            self._file.close()


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """The metadata records of a recording (complete files only; {} otherwise)."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror}") from None
    except Exception:
        return _metadata_non_seeking(path)


def _metadata_non_seeking(path) -> dict[str, dict[str, str]]:
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader
    out = {}
    try:
        with open(path, "rb") as f:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Metadata):
                    out[record.name] = dict(record.metadata)
    except Exception:  # a truncated tail ends the stream
        pass
    return out


def read_messages(path: str | os.PathLike, topics: list[str] | None = None,
                  on_bad=None) -> Iterator[messages.Message]:
    """Every decodable message of a recording in file (arrival) order.
    A file cut short by a crash yields everything up to its last complete chunk."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: recording not found")
    with open(p, "rb") as f:
        head = f.read(8)
    if head[:5] != b"\x89MCAP":
        raise RecordingError(f"{p}: not an MCAP recording")
    yield from _iter(p, topics, on_bad)


def count_messages(path: str | os.PathLike, topics: list[str] | None = None) -> dict[str, int]:
    """Records per topic (= message TYPE) without decoding them: what replay needs
    of the pipeline outputs it recomputes anyway. A complete file says in its
    summary; one cut short by a crash is scanned."""
    counts: dict[str, int] = {}
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None and summary.statistics is not None:
            for cid, n in summary.statistics.channel_message_counts.items():
                topic = summary.channels[cid].topic
                if topics is None or topic in topics:
                    counts[topic] = counts.get(topic, 0) + n
            return counts
    except Exception:  # no usable summary (a crashed recording): count by reading
        counts = {}
    with open(path, "rb") as f:
        it = NonSeekingReader(f).iter_messages(topics=topics, log_time_order=False)
        while True:
            try:
                _schema, channel, _rec = next(it)
            except StopIteration:
                break
            except Exception:  # truncated chunk at the end of a crashed recording
                break
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def _iter(p: Path, topics, on_bad) -> Iterator[messages.Message]:
    with open(p, "rb") as f:
        reader = NonSeekingReader(f)
        it = reader.iter_messages(topics=topics, log_time_order=False)
        while True:
            try:
                _schema, _channel, rec = next(it)
            except StopIteration:
                return
            except Exception:  # truncated chunk at the end of a crashed recording
                return
            try:
                yield messages.decode(rec.data)
            except MessageError as exc:
                if on_bad is not None:
                    on_bad(exc)


def recording_path(settings: config.Settings, name: str) -> Path:
    """Where a recording called `name` goes: [recorder] directory, else
    $STATE_DIRECTORY/recordings, else ./recordings."""
    base = settings.recorder.directory or (
        os.path.join(os.environ["STATE_DIRECTORY"], "recordings") if os.environ.get("STATE_DIRECTORY") else "recordings")
    p = Path(base)
    if settings.recorder.directory and not p.is_absolute():
        p = config.resolve_path(settings, settings.recorder.directory)
    name = name if name.endswith(".mcap") else name + ".mcap"
    return p / name


def rotate(directory: Path, keep: int, max_total_mb: float) -> list[Path]:
    """Delete the oldest recordings beyond `keep` files or `max_total_mb`; returns what went."""
    files = sorted(directory.glob("*.mcap"), key=lambda f: f.stat().st_mtime, reverse=True)
    removed, total = [], 0.0
    for i, f in enumerate(files):
        size_mb = f.stat().st_size / 1e6
        if i >= keep or total + size_mb > max_total_mb and i > 0:
            try:
                f.unlink()
                removed.append(f)
            except OSError:
                pass
        else:
            total += size_mb
    return removed



