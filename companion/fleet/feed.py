"""Fleet position reports exchanged over MQTT: topics and payloads (pure, no I/O).

A companion publishes its own position to `{prefix}/{geohash cell}/{sender}` and reads
the 3 x 3 cell block around it (`companion.fleet.geohash`). The sender's name is taken from the
topic, which the broker's ACL ties to the authenticated user; a payload naming someone
else is refused. Times are UNIX seconds of the measurement; the receiver turns them into
its own clock by the age at arrival, so the fleet's clocks must agree (GNSS/NTP) to
within `mqtt.fleet_future_tolerance_s`.

Payload (JSON, schema `companion.fleet_report/1`, docs/schemas/fleet_report.schema.json):
    {"schema": "companion.fleet_report/1", "sender": "companion-7", "t_unix_s": 1.7e9,
     "lat_deg": 47.39, "lon_deg": 8.54, "alt_m": 538.0,
     "v_ned_mps": [n, e, d] | null, "accuracy_m": 5.0 | null}
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from companion.fleet import geohash

REPORT_SCHEMA = "companion.fleet_report/1"


@dataclass(frozen=True)
class FleetReport:
    """One neighbor's position as a fleet member reported it (WGS-84, UNIX time)."""

    sender: str
    t_unix_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    v_ned_mps: tuple[float, float, float] | None
    accuracy_m: float | None


def report_topic(prefix: str, lat_deg: float, lon_deg: float, precision: int, sender: str) -> str:
    """Where a report at (lat, lon) is published."""
    return f"{prefix}/{geohash.encode(lat_deg, lon_deg, precision)}/{sender}"


def subscriptions(prefix: str, lat_deg: float, lon_deg: float, precision: int) -> list[str]:
    """Topic filters for the cell block around (lat, lon)."""
    return [f"{prefix}/{cell}/+" for cell in geohash.block(lat_deg, lon_deg, precision)]


def encode_report(rep: FleetReport) -> bytes:
    return json.dumps(
        {
            "schema": REPORT_SCHEMA,
            "sender": rep.sender,
            "t_unix_s": rep.t_unix_s,
            "lat_deg": rep.lat_deg,
            "lon_deg": rep.lon_deg,
            "alt_m": rep.alt_m,
            "v_ned_mps": None if rep.v_ned_mps is None else list(rep.v_ned_mps),
            "accuracy_m": rep.accuracy_m,
        },
        separators=(",", ":"),
    ).encode()


def _number(doc: dict[str, object], key: str) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{key} is not a number")
    if not math.isfinite(value):
        raise ValueError(f"{key} is not finite")
    return float(value)


def decode_report(
    topic: str,
    payload: bytes,
    prefix: str,
    own_id: str,
    now_unix_s: float,
    max_age_s: float,
    future_tolerance_s: float,
) -> FleetReport | str:
    """The report in one MQTT message, or the reason it is refused (a short phrase)."""
    parts = topic.split("/")
    if len(parts) != 3 or parts[0] != prefix or not parts[1] or not parts[2]:
        return "unexpected topic"
    sender = parts[2]
    if sender == own_id:
        return "own report"
    try:
        doc = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return "not JSON"
    if not isinstance(doc, dict):
        return "not a JSON object"
    if doc.get("schema") != REPORT_SCHEMA:
        return "unknown schema"
    if doc.get("sender") != sender:
        return "sender differs from topic"
    try:
        t = _number(doc, "t_unix_s")
        lat, lon, alt = (_number(doc, k) for k in ("lat_deg", "lon_deg", "alt_m"))
        raw_v = doc.get("v_ned_mps")
        v: tuple[float, float, float] | None = None
        if raw_v is not None:
            if not isinstance(raw_v, list) or len(raw_v) != 3:
                raise ValueError("v_ned_mps is not three numbers")
            vn, ve, vd = (_number({"v": x}, "v") for x in raw_v)
            v = (vn, ve, vd)
        acc = None if doc.get("accuracy_m") is None else _number(doc, "accuracy_m")
    except ValueError as exc:
        return f"invalid field: {exc}"
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return "lat/lon out of range"
    if acc is not None and acc <= 0.0:
        return "invalid accuracy"
    if t > now_unix_s + future_tolerance_s:
        return "future-dated"
    if now_unix_s - t > max_age_s:
        return "stale"
    return FleetReport(sender, t, lat, lon, alt, v, acc)
