"""Flight logs: every tick's record as MCAP with JSON schemas, raw MAVLink as a `.tlog`.

MCAP (Foxglove opens it; `mcap` reads it) is written without chunking and flushed by the
caller at least once a second, so a `kill -9` loses at most the last second: a truncated
file reads up to its last whole record (`read_ticks`). Channels:

* `/companion/meta` (once): scenario/config parameters, schema `companion.Meta`;
* `/companion/tick` (every tick): the record built by `CompanionCore`, schema
  `companion.Tick` (`TICK_SCHEMA` below documents every field).

The `.tlog` is the standard MAVLink telemetry log: each message prefixed by its 8-byte
big-endian receive time in microseconds since the Unix epoch; pymavlink's `mavlogdump.py`
and QGroundControl read it.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from pymavlink.dialects.v20 import common as M

from companion.errors import CompanionError

_VEC3 = {"type": ["array", "null"], "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
TICK_SCHEMA: dict[str, Any] = {
    "title": "companion.Tick",
    "description": "One control tick of the drone safety companion (local NED, SI units).",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "tick time, companion clock, s"},
        "own_p_ned_m": _VEC3 | {"description": "own position, local NED, m"},
        "own_v_ned_mps": _VEC3 | {"description": "own velocity, local NED, m/s"},
        "commanding": {"type": "boolean", "description": "a setpoint was sent this tick"},
        "not_ready": {"type": "string", "description": "why no setpoint was sent ('' if sent)"},
        "u_nom_ned_mps": _VEC3 | {"description": "nominal command ū, m/s"},
        "u_cmd_ned_mps": _VEC3 | {"description": "filtered command sent, m/s"},
        "action": {"enum": ["pass", "filter", "softened", "brake", "none"]},
        "qp_status": {"type": "string"},
        "soft_status": {"type": "string"},
        "solve_time_us": {"type": "number"},
        "compute_us": {"type": "number", "description": "whole tick compute time, µs"},
        "reason": {"type": "string"},
        "violation_mps": {
            "type": ["number", "null"],
            "description": "worst barrier-row violation of the command sent, at the vehicle's "
            "saturated response (0: every row holds), m/s",
        },
        "neighbors": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "id": {"type": "string", "description": "icao:XXXXXX, sys:N or fleet:NAME"},
                    "source": {"type": "string"},
                    "p_est_ned_m": _VEC3,
                    "v_est_ned_mps": _VEC3,
                    "bound_m": {"type": "number", "description": "position-error bound b_i, m"},
                    "h": {"type": ["number", "null"], "description": "AI-CBF value h_i"},
                    "active": {"type": "boolean", "description": "its row binds the QP"},
                },
            },
        },
        "threat": {"type": ["object", "null"]},
        "jitter_ms": {"type": "number", "description": "tick start minus its schedule, ms"},
        "events": {
            "type": "array",
            "description": "transitions this tick (also published on MQTT .../events)",
            "items": {
                "type": "object",
                "properties": {
                    "kind": {
                        "enum": [
                            "commanding_start",
                            "commanding_stop",
                            "intervention_start",
                            "intervention_end",
                            "fallback_start",
                            "fallback_end",
                        ]
                    },
                    "detail": {"type": "string"},
                },
            },
        },
    },
    "required": ["t_s", "commanding", "action", "neighbors"],
}
META_SCHEMA: dict[str, Any] = {"title": "companion.Meta", "type": "object"}


class LogError(CompanionError):
    """A log file cannot be read."""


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

    def tick(self, t_ns: int, record: dict[str, Any]) -> None:
        self._seq += 1
        self._writer.add_message(self._tick_ch, t_ns, json.dumps(record).encode(), t_ns, self._seq)

    def raw(self, t_unix_us: int, data: bytes) -> None:
        """Append every whole MAVLink message in `data` to the .tlog."""
        if self._tlog is None:
            return
        try:
            msgs = self._split.parse_buffer(data) or []
        except M.MAVError:
            msgs = []
        self._split.buf = bytearray()
        self._split.buf_index = 0
        self._split.expected_length = M.HEADER_LEN_V1 + 2
        stamp = struct.pack(">Q", t_unix_us)
        for msg in msgs:
            if msg.get_type() != "BAD_DATA":
                self._tlog.write(stamp + bytes(msg.get_msgbuf()))

    def flush(self) -> None:
        self._fh.flush()
        if self._tlog is not None:
            self._tlog.flush()

    def close(self) -> None:
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._fh.close()
        if self._tlog is not None:
            self._tlog.close()


def iter_log(path: Path) -> Iterator[tuple[str, dict[str, Any]]]:
    """(topic, record) of every whole message; a truncated tail ends the iteration."""
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise LogError(f"cannot read {path}: {exc.strerror}") from exc
    with fh:
        channels: dict[int, str] = {}
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    yield channels[rec.channel_id], json.loads(rec.data)
                elif isinstance(rec, Schema):
                    continue
        except (McapError, EOFError, struct.error, ValueError) as exc:
            if not channels:
                raise LogError(f"{path} is not an MCAP flight log: {exc}") from exc


def read_ticks(path: Path) -> list[dict[str, Any]]:
    """All tick records that were written before the file ended."""
    return [r for topic, r in iter_log(path) if topic == "/companion/tick"]
