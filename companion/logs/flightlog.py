"""Flight logs: every tick's record as MCAP with JSON schemas, raw MAVLink as a `.tlog`.

MCAP (Foxglove opens it; `mcap` reads it) is written without chunking and flushed by the
caller at least once a second, so a `kill -9` loses at most the last second: a truncated
file reads up to its last whole record (`read_ticks`). Channels:

* `/companion/meta` (once): scenario/config parameters, schema `companion.Meta`;
* `/companion/tick` (every tick): the record built by `CompanionCore`, schema
  `companion.Tick`, generated from `companion.logs.record.TickRecord`.

The `.tlog` is the standard MAVLink telemetry log: each message prefixed by its 8-byte
big-endian receive time in microseconds since the Unix epoch; pymavlink's `mavlogdump.py`
and QGroundControl read it.

`FlightRecorder` is how the daemon writes: a thread of its own, parts rotated by size
(`companion-{stamp}.mcap`, then `companion-{stamp}_p002.mcap`, ...; each part starts with
the meta record, so each reads alone, and `flight_parts` finds them all), closed parts
recompressed as zstd chunks, the oldest parts in the folder deleted beyond `keep`, and
logging paused below a free-space floor. A write error of any kind suspends logging with
one log line and retries on a fixed period; what could not be written is counted. It never
raises into the flight.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import math
import os
import re
import shutil
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, cast

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from pymavlink.dialects.v20 import common as M

from companion.errors import LogError
from companion.link.codec import parse_frames
from companion.logs.record import TICK_SCHEMA, TickRecord

META_SCHEMA: dict[str, Any] = {"title": "companion.Meta", "type": "object"}


def json_safe(obj: Any) -> Any:
    """Replace non-finite floats by None so the JSON is standard."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


class FlightLog:
    """Writes the MCAP tick log and the raw `.tlog` of one run."""

    def __init__(self, mcap_path: Path, tlog_path: Path | None = None) -> None:
        mcap_path.parent.mkdir(parents=True, exist_ok=True)
        self.mcap_path = mcap_path
        self._fh: IO[bytes] = mcap_path.open("wb")
        self._writer = Writer(
            self._fh, use_chunking=False, compression=CompressionType.NONE, use_statistics=False
        )
        self._writer.start(profile="", library="drone-safety-companion")
        tick_schema = self._writer.register_schema(
            "companion.Tick", "jsonschema", json.dumps(TICK_SCHEMA).encode()
        )
        meta_schema = self._writer.register_schema(
            "companion.Meta", "jsonschema", json.dumps(META_SCHEMA).encode()
        )
        self._tick_ch = self._writer.register_channel("/companion/tick", "json", tick_schema)
        self._meta_ch = self._writer.register_channel("/companion/meta", "json", meta_schema)
        self._seq = 0
        self._tlog: IO[bytes] | None = tlog_path.open("wb") if tlog_path else None
        self._split = M.MAVLink(None)
        self._split.robust_parsing = True

    def meta(self, t_ns: int, data: dict[str, Any]) -> None:
        self._writer.add_message(self._meta_ch, t_ns, json.dumps(data).encode(), t_ns, 0)

    def tick(self, t_ns: int, record: TickRecord) -> None:
        self._seq += 1
        self._writer.add_message(self._tick_ch, t_ns, json.dumps(record).encode(), t_ns, self._seq)

    def raw(self, t_unix_us: int, data: bytes) -> None:
        """Append every whole MAVLink message in `data` to the .tlog."""
        if self._tlog is None:
            return
        msgs, _ = parse_frames(self._split, data)
        stamp = struct.pack(">Q", t_unix_us)
        for msg in msgs:
            if msg.get_type() != "BAD_DATA":
                self._tlog.write(stamp + bytes(msg.get_msgbuf()))

    def flush(self) -> None:
        self._fh.flush()
        if self._tlog is not None:
            self._tlog.flush()

    def size_bytes(self) -> int:
        return self._fh.tell() + (self._tlog.tell() if self._tlog is not None else 0)

    def abandon(self) -> None:
        """Close the files without the MCAP footer (after a write error): the part reads
        back up to its last whole record."""
        for fh in (self._fh, self._tlog):
            if fh is not None:
                with contextlib.suppress(OSError):
                    fh.close()

    def close(self) -> None:
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._fh.close()
        if self._tlog is not None:
            self._tlog.close()


def recompress(path: Path) -> None:
    """Rewrite a closed MCAP part as zstd-compressed chunks (same records), in place; on an
    error the part stays as it was and the half-written copy is removed."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        _rewrite_compressed(path, tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def _rewrite_compressed(path: Path, tmp: Path) -> None:
    with path.open("rb") as src, tmp.open("wb") as dst:
        writer = Writer(dst, compression=CompressionType.ZSTD)
        writer.start(profile="", library="drone-safety-companion")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        try:
            for rec in StreamReader(src, skip_magic=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel) and rec.schema_id in schemas:
                    channels[rec.id] = writer.register_channel(
                        rec.topic, rec.message_encoding, schemas[rec.schema_id]
                    )
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    writer.add_message(
                        channels[rec.channel_id],
                        rec.log_time,
                        rec.data,
                        rec.publish_time,
                        rec.sequence,
                    )
        except (McapError, EOFError, struct.error, ValueError):
            pass  # a part cut short by a write error: keep what was whole
        writer.finish()  # type: ignore[no-untyped-call]


_PART = re.compile(r"^(companion-\d{8}-\d{6})(?:_p(\d{3,}))?\.mcap$")


def flight_parts(path: Path) -> list[Path]:
    """The MCAP parts of one flight, in order: `path` is a part or a folder holding one
    flight's parts (a folder of several flights is refused, naming them); a file not named
    like a part is a flight of its own."""
    if path.is_dir():
        stems = sorted({m.group(1) for p in path.iterdir() if (m := _PART.match(p.name))})
        if not stems:
            raise LogError(f"{path}: no companion-*.mcap flight log in this folder")
        if len(stems) > 1:
            raise LogError(
                f"{path} holds {len(stems)} flights ({', '.join(stems)}): name one of its parts"
            )
        stem, folder = stems[0], path
    else:
        m = _PART.match(path.name)
        if m is None:
            return [path]
        stem, folder = m.group(1), path.parent
    found = {}
    for p in folder.iterdir():
        m = _PART.match(p.name)
        if m is not None and m.group(1) == stem:
            found[int(m.group(2) or 1)] = p
    return [found[k] for k in sorted(found)]


def _kind(exc: BaseException) -> str:
    """A short name for a write failure (STATUSTEXT-sized)."""
    if isinstance(exc, OSError):
        if exc.errno == errno.ENOSPC:
            return "disk full"
        return (exc.strerror or type(exc).__name__)[:30]
    return type(exc).__name__


@dataclass
class RecorderSettings:
    """How `FlightRecorder` bounds its files (see `DaemonConfig`)."""

    max_part_bytes: int
    keep_parts: int
    min_free_bytes: int
    retry_s: float
    compress: bool
    queue_max: int = 6000  # records waiting for the writer (2 min at 50 Hz)


@dataclass
class RecorderCounters:
    """Each field is written by one thread only: the `*_queue_full` ones by the flight's
    (records refused because the writer fell behind), the others by the writer."""

    ticks_queue_full: int = 0
    raw_queue_full: int = 0
    ticks_written: int = 0
    ticks_dropped: int = 0
    raw_dropped: int = 0
    write_errors: int = 0
    parts: int = 0
    parts_deleted: int = 0
    reasons: dict[str, int] = field(default_factory=dict)


class FlightRecorder:
    """The daemon's flight log, written by a thread of its own (see the module docstring).

    `tick` and `raw` only append to bounded queues (never block, never raise); the thread
    writes every `flush_s`. `state` is "" while writing, else why logging is suspended;
    `notice()` returns a one-line change of state once, for the daemon to announce.
    """

    def __init__(
        self,
        folder: Path,
        stamp: str,
        meta: dict[str, Any],
        settings: RecorderSettings,
        logger: logging.Logger | None = None,
        flush_s: float = 0.25,
        disk_free: Callable[[Path], int] | None = None,
    ) -> None:
        self.folder, self.stamp, self.settings = folder, stamp, settings
        self._meta = meta
        self._log = logger or logging.getLogger(__name__)
        self._flush_s = flush_s
        self._free = disk_free or (lambda p: shutil.disk_usage(p).free)
        self.mcap_path = folder / f"{stamp}.mcap"
        self.parts: list[Path] = []
        self.counters = RecorderCounters()
        self.state = "starting"
        self._notices: deque[str] = deque(maxlen=8)
        self._ticks: deque[tuple[int, TickRecord]] = deque()
        self._raw: deque[tuple[int, bytes]] = deque()
        self._part: FlightLog | None = None
        self._retry_at = 0.0
        self._stop = threading.Event()
        self._closing: dict[str, Any] | None = None
        self._thread = threading.Thread(target=self._run, name="log-writer", daemon=True)

    # -- the flight's side (event loop) -------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def tick(self, t_ns: int, record: TickRecord) -> None:
        if len(self._ticks) >= self.settings.queue_max:  # the writer is stalled: keep the
            self.counters.ticks_queue_full += 1  # oldest (only the writer thread pops)
            return
        self._ticks.append((t_ns, record))

    def raw(self, t_unix_us: int, data: bytes) -> None:
        if len(self._raw) >= 4 * self.settings.queue_max:
            self.counters.raw_queue_full += 1
            return
        self._raw.append((t_unix_us, data))

    def notice(self) -> str | None:
        return self._notices.popleft() if self._notices else None

    def close(self, counters: dict[str, Any]) -> None:
        """Write what is queued and the closing counters (with the recorder's own), stop."""
        self._closing = counters
        self._stop.set()
        self._thread.join(30.0)

    # -- the writer thread ----------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.wait(self._flush_s):
            self._cycle()
        # The last cycle never rotates: a part closed here would take the closing counters
        # with it unwritten. The last part may so end over the limit by what was queued at
        # close (at most the queues' bounds, after a stall).
        self._cycle(rotate=False)
        closing = (self._closing or {}) | {"log": self.counters_dict()}
        if self._part is not None:
            try:
                self._part.meta(time.time_ns(), closing)
                self._part.close()
            except OSError as exc:
                self._fail(_kind(exc), f"closing {self._part.mcap_path.name}: {exc}")

    def counters_dict(self) -> dict[str, Any]:
        c = self.counters
        return {
            "ticks_written": c.ticks_written,
            "ticks_dropped": c.ticks_dropped + c.ticks_queue_full,
            "raw_dropped": c.raw_dropped + c.raw_queue_full,
            "write_errors": c.write_errors,
            "parts": c.parts,
            "parts_deleted": c.parts_deleted,
            "failures_by_kind": dict(c.reasons),
            "state": self.state,
        }

    def _say(self, text: str) -> None:
        self._notices.append(text)

    def _fail(self, kind: str, detail: str) -> None:
        """Suspend logging: one line per new kind of failure, the part abandoned, retry
        after `retry_s` (what arrives meanwhile is counted as dropped). Every failure,
        failed retries too, is counted by kind."""
        self.counters.write_errors += 1
        self.counters.reasons[kind] = self.counters.reasons.get(kind, 0) + 1
        if self.state != kind:
            self._log.error(
                "flight log suspended: %s (%s); flight unaffected, retry every %.0f s",
                kind,
                detail,
                self.settings.retry_s,
            )
            self._say(f"Companion log stopped: {kind}")
        self.state = kind
        if self._part is not None:
            with contextlib.suppress(OSError, ValueError):
                self._part.abandon()
        self._part = None
        self._retry_at = time.monotonic() + self.settings.retry_s

    def _discard(self) -> None:
        n, self._ticks = len(self._ticks), deque()
        self.counters.ticks_dropped += n
        m, self._raw = len(self._raw), deque()
        self.counters.raw_dropped += m

    def _open_part(self) -> bool:
        if time.monotonic() < self._retry_at:
            return False
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            free = self._free(self.folder)
            if free < self.settings.min_free_bytes:
                self._fail("disk full", f"{free / 1e6:.1f} MB free, below the floor")
                return False
            k = len(self.parts) + 1
            name = self.stamp if k == 1 else f"{self.stamp}_p{k:03d}"
            part = FlightLog(self.folder / f"{name}.mcap", self.folder / f"{name}.tlog")
            part.meta(time.time_ns(), self._meta | {"part": k})
        except OSError as exc:
            self._fail(_kind(exc), f"opening a log part: {exc}")
            return False
        self._part = part
        self.parts.append(part.mcap_path)
        self.counters.parts += 1
        if self.state not in ("", "starting"):
            self._log.warning("flight log resumed in %s", part.mcap_path.name)
            self._say("Companion log resumed")
        self.state = ""
        self._prune()
        return True

    def _prune(self) -> None:
        """Keep the newest `keep_parts` MCAP parts in the folder (with their .tlog)."""
        mine = set(self.parts[-1:])
        every = sorted(
            (p for p in self.folder.glob("companion-*.mcap") if p not in mine),
            key=lambda p: p.stat().st_mtime,
        )
        for old in every[: max(0, len(every) + 1 - self.settings.keep_parts)]:
            with contextlib.suppress(OSError):
                old.unlink()
                old.with_suffix(".tlog").unlink(missing_ok=True)
                self.counters.parts_deleted += 1

    def _rotate(self) -> None:
        assert self._part is not None
        done = self._part
        self._part = None
        try:
            done.meta(time.time_ns(), {"log": self.counters_dict(), "next_part": True})
            done.close()
            if self.settings.compress:
                recompress(done.mcap_path)
        except (OSError, McapError) as exc:
            self._fail(_kind(exc), f"closing {done.mcap_path.name}: {exc}")

    def _cycle(self, rotate: bool = True) -> None:
        if self._part is None and not self._open_part():
            self._discard()
            return
        assert self._part is not None
        try:
            while self._ticks:  # a record leaves the queue once written (or counted dropped)
                self._part.tick(*self._ticks[0])
                self._ticks.popleft()
                self.counters.ticks_written += 1
            while self._raw:
                self._part.raw(*self._raw[0])
                self._raw.popleft()
            self._part.flush()
            free = self._free(self.folder)
            if free < self.settings.min_free_bytes:
                self._fail("disk full", f"{free / 1e6:.1f} MB free, below the floor")
                return
            if rotate and self._part.size_bytes() >= self.settings.max_part_bytes:
                self._rotate()
        except (OSError, ValueError) as exc:
            self._fail(_kind(exc), f"writing the log: {exc}")


@dataclass(frozen=True)
class Damage:
    """A stretch of a log part that could not be read: bytes [start, end) of `size`.
    `tail`: the part simply ends there (an unclean exit's last record); otherwise records
    were lost in the middle (the file was damaged) and reading resumed at `end`."""

    path: Path
    start_byte: int
    end_byte: int
    size_bytes: int
    reason: str
    tail: bool

    def describe(self) -> str:
        lost = self.end_byte - self.start_byte
        share = 100.0 * lost / max(self.size_bytes, 1)
        where = f"{self.path.name}: bytes {self.start_byte}-{self.end_byte} of {self.size_bytes}"
        what = "unreadable to the end (an unclean exit's cut)" if self.tail else "damaged, skipped"
        return f"{where} {what}: {lost} bytes ({share:.2g} % of the part) unread ({self.reason})"


def iter_log(
    path: Path, damage: list[Damage] | None = None
) -> Iterator[tuple[str, dict[str, Any]]]:
    """(topic, record) of every whole message of the flight `path` names — a part, any
    part, or a folder holding one flight (`flight_parts`). What could not be read is
    appended to `damage`: a truncated tail ends a part; in the middle, reading resumes at
    the next whole message."""
    for part in flight_parts(path):
        yield from iter_part(part, damage)


def iter_part(
    path: Path, damage: list[Damage] | None = None
) -> Iterator[tuple[str, dict[str, Any]]]:
    """The records of one part; see `iter_log`. Messages of an unchunked part carry no
    CRC: damage is found where a record's framing or its JSON breaks (chunks' CRCs are
    checked)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LogError(f"cannot read {path}: {exc.strerror}") from exc
    channels: dict[int, str] = {}
    pos = 0
    while True:
        buf = io.BytesIO(data)
        buf.seek(pos)
        good = pos
        try:
            reader = StreamReader(buf, skip_magic=pos > 0, validate_crcs=True)
            for rec in reader.records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    yield channels[rec.channel_id], json.loads(rec.data)
                good = buf.tell()
            return
        except Exception as exc:  # mcap's framing and CRCs, zstd, lz4, JSON: many kinds
            if not channels:
                raise LogError(f"{path} is not an MCAP flight log: {exc}") from exc
            reason = f"{type(exc).__name__}: {exc}"[:120]
        resume = _resync(data, good + 1, channels)
        if damage is not None:
            end = len(data) if resume is None else resume
            damage.append(Damage(path, good, end, len(data), reason, resume is None))
        if resume is None:
            return
        pos = resume


def _resync(data: bytes, start: int, channels: dict[int, str]) -> int | None:
    """The offset at or after `start` of the next record that reads whole: a message on a
    known channel whose JSON decodes, or a chunk (CRC checked) holding one; None if none."""
    opcodes = (b"\x05", b"\x06")
    q = start
    while True:
        hits = [i for i in (data.find(op, q) for op in opcodes) if i >= 0]
        if not hits:
            return None
        q = min(hits)
        if not _plausible(data, q, channels):
            q += 1
            continue
        buf = io.BytesIO(data)
        buf.seek(q)
        try:
            rec = next(iter(StreamReader(buf, skip_magic=True, validate_crcs=True).records))
            if isinstance(rec, Message) and rec.channel_id in channels:
                json.loads(rec.data)
                return q
        except Exception:  # as in `iter_part` (StopIteration: nothing after q)
            pass
        q += 1


_MAX_RECORD_BYTES = 64 << 20  # a tick record is ~1 kB, a recompressed chunk a few MB


def _plausible(data: bytes, q: int, channels: dict[int, str]) -> bool:
    """A record header at q whose length fits in the file (and, for a message, whose
    channel is known): checked before parsing, so garbage costs a few bytes' look each."""
    if q + 9 > len(data):
        return False
    (length,) = struct.unpack_from("<Q", data, q + 1)
    if length > _MAX_RECORD_BYTES or q + 9 + length > len(data):
        return False
    if data[q] == 0x05:
        return length >= 22 and struct.unpack_from("<H", data, q + 9)[0] in channels
    return True


def read_ticks(path: Path) -> list[TickRecord]:
    """All tick records that were written before the file ended."""
    return [cast(TickRecord, r) for topic, r in iter_log(path) if topic == "/companion/tick"]
