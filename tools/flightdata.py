"""Flight data from any of three sources, in one columnar, bounded-memory form.

* the companion's own MCAP log (every tick: own state, commands, neighbors, QP);
* a MAVLink `.tlog` (pymavlink): own LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED
  setpoints, ADSB_VEHICLE and other systems' GLOBAL_POSITION_INT traffic;
* a PX4 `.ulg` (pyulog): vehicle_local_position, trajectory_setpoint,
  transponder_report, vehicle_command.

Series longer than `cap` samples are decimated by doubling their stride (memory stays
bounded for hour-long logs); summary statistics are accumulated on every sample.
"""

from __future__ import annotations

import math
import sys
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.core import tracks
from companion.errors import LogError
from companion.geodesy import LocalFrame
from companion.logs.flightlog import Damage, iter_log

Arr = NDArray[np.float64]

MCAP_MAGIC = b"\x89MCAP0\r\n"
ULOG_MAGIC = b"ULog\x01\x12\x35"


class Series:
    """Rows of `width` floats; keeps at most `cap` rows by doubling the stride."""

    def __init__(self, width: int, cap: int = 20_000) -> None:
        self.width = width
        self.cap = cap
        self.stride = 1
        self._seen = 0
        self._data = array("d")

    def add(self, *values: float) -> None:
        self._seen += 1
        if (self._seen - 1) % self.stride:
            return
        self._data.extend(values)
        if len(self._data) // self.width > self.cap:
            rows = np.frombuffer(self._data, dtype=float).reshape(-1, self.width)[::2]
            self._data = array("d", rows.ravel().tolist())
            self.stride *= 2

    def array(self) -> Arr:
        return np.frombuffer(self._data, dtype=float).reshape(-1, self.width).copy()

    def __len__(self) -> int:
        return len(self._data) // self.width


@dataclass
class NeighborTrack:
    """t, n, e, d, bound, h, active (estimates) or t, n, e, d (reports)."""

    source: str = ""
    rows: Series = field(default_factory=lambda: Series(7))
    min_h: float = math.inf
    min_est_sep_m: float = math.inf


@dataclass
class FlightData:
    kind: str  # "companion", "tlog", "ulog"
    path: Path
    own: Series = field(default_factory=lambda: Series(7))  # t, p(3), v(3)
    cmd: Series = field(default_factory=lambda: Series(7))  # t, u_nom(3), u_cmd(3)
    ticks: Series = field(
        default_factory=lambda: Series(5, cap=400_000)
    )  # t, action, solve, compute, jitter
    neighbors: dict[str, NeighborTrack] = field(default_factory=dict)
    actions: Counter[str] = field(default_factory=Counter)
    qp_status: Counter[str] = field(default_factory=Counter)
    commands: Counter[str] = field(default_factory=Counter)
    r_min_m: float | None = None
    r_v_m: float | None = None
    n_records: int = 0
    commanding: int = 0
    notes: list[str] = field(default_factory=list)
    damage: list[str] = field(default_factory=list)  # data lost in the middle: never judged SAFE
    config: dict[str, Any] | None = None
    final_counters: dict[str, Any] | None = None

    def track(self, ident: str, source: str) -> NeighborTrack:
        tr = self.neighbors.get(ident)
        if tr is None:
            tr = self.neighbors[ident] = NeighborTrack(source)
        return tr


ACTIONS = ["pass", "filter", "softened", "brake", "none"]


def _progress(n: int, label: str) -> None:
    if sys.stderr.isatty() and n % 5000 == 0:
        sys.stderr.write(f"\r{label}: {n} records")
        sys.stderr.flush()


def detect(path: Path) -> str:
    if path.is_dir():
        return "companion"  # a folder of one flight's rotated parts
    try:
        with path.open("rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise LogError(f"cannot read {path}: {exc.strerror}") from exc
    if not head:
        raise LogError(f"{path} is empty")
    if head.startswith(MCAP_MAGIC):
        return "companion"
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if len(head) >= 9 and head[8] in (0xFD, 0xFE):
        return "tlog"
    raise LogError(f"{path}: not a companion MCAP log, a MAVLink .tlog or a PX4 .ulg")


def read(path: Path) -> FlightData:
    """Read any supported log; raises LogError with the reason if nothing is readable."""
    kind = detect(path)
    reader = {"companion": read_companion, "tlog": read_tlog, "ulog": read_ulog}[kind]
    data = reader(path)
    if sys.stderr.isatty():
        sys.stderr.write("\n")
    if len(data.own) == 0 and len(data.cmd) == 0 and not data.neighbors:
        raise LogError(f"{path}: no own state, setpoints or traffic could be read")
    return data


def _vec(v: Any) -> list[float]:
    return [math.nan] * 3 if v is None else [float(x) for x in v]


_CUT_MAX_BYTES = 256 << 10


def read_companion(path: Path) -> FlightData:
    fd = FlightData("companion", path)
    action_code = {a: i for i, a in enumerate(ACTIONS)}
    lost: list[Damage] = []
    for topic, rec in iter_log(path, lost):
        if topic == "/companion/meta":
            if "config" in rec:
                fd.config = rec["config"]
                fd.r_min_m = float(rec["config"]["barrier"]["r_h_m"])
                fd.r_v_m = float(rec["config"]["barrier"]["r_v_m"])
            elif "ticks" in rec:
                fd.final_counters = rec
            continue
        fd.n_records += 1
        _progress(fd.n_records, "analyse")
        t = float(rec["t_s"])
        if rec.get("own_p_ned_m") is not None:
            fd.own.add(t, *rec["own_p_ned_m"], *_vec(rec.get("own_v_ned_mps")))
        fd.commanding += bool(rec.get("commanding"))
        fd.actions[rec.get("action", "none")] += 1
        fd.qp_status[rec.get("qp_status", "not_run")] += 1
        if rec.get("u_cmd_ned_mps") is not None:
            fd.cmd.add(t, *_vec(rec.get("u_nom_ned_mps")), *_vec(rec["u_cmd_ned_mps"]))
        fd.ticks.add(
            t,
            float(action_code.get(rec.get("action", "none"), 4)),
            float(rec.get("solve_time_us", 0.0)),
            float(rec.get("compute_us", 0.0)),
            float(rec.get("jitter_ms", 0.0)),
        )
        own = rec.get("own_p_ned_m")
        for nb in rec.get("neighbors", []):
            tr = fd.track(nb["id"], nb.get("source", ""))
            h = math.nan if nb.get("h") is None else float(nb["h"])
            p = nb["p_est_ned_m"]
            tr.rows.add(t, *p, float(nb["bound_m"]), h, float(bool(nb.get("active"))))
            if math.isfinite(h):
                tr.min_h = min(tr.min_h, h)
            if own is not None:
                tr.min_est_sep_m = min(tr.min_est_sep_m, math.dist(own, p))
    # A cut by an unclean exit loses the unflushed records (flushed every 0.25 s, ~1 kB a
    # tick); an unreadable end beyond _CUT_MAX_BYTES (some 5 s of flight) is damage too.
    cut = [d for d in lost if d.tail and d.end_byte - d.start_byte <= _CUT_MAX_BYTES]
    fd.damage += [d.describe() for d in lost if d not in cut]
    fd.notes += [d.describe() for d in cut]
    if fd.final_counters is None:
        fd.notes.append(
            "log has no closing counters: the companion did not exit cleanly "
            "(killed, or still running); analysed what was written"
        )
    return fd


def read_tlog(path: Path) -> FlightData:
    from pymavlink import mavutil

    fd = FlightData("tlog", path)
    try:
        conn = mavutil.mavlink_connection(str(path), dialect="common", robust_parsing=True)
    except Exception as exc:  # pymavlink raises bare Exceptions for unreadable files
        raise LogError(f"{path}: cannot open as a tlog: {exc}") from exc
    origin: LocalFrame | None = None
    t0: float | None = None
    bad = 0
    try:
        while True:
            try:
                msg = conn.recv_match()
            except Exception:  # a cut file ends mid-message
                fd.notes.append("tlog ends in a truncated message")
                break
            if msg is None:
                break
            kind = msg.get_type()
            if kind == "BAD_DATA":
                bad += 1
                continue
            fd.n_records += 1
            _progress(fd.n_records, "analyse")
            ts = float(getattr(msg, "_timestamp", 0.0))
            t0 = ts if t0 is None else t0
            t = ts - t0
            src = msg.get_srcSystem()
            if kind in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION") and (
                origin is None or kind == "GPS_GLOBAL_ORIGIN"
            ):
                origin = LocalFrame(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            elif kind == "LOCAL_POSITION_NED" and msg.get_srcComponent() == 1:
                fd.own.add(t, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                fd.cmd.add(t, *[math.nan] * 3, msg.vx, msg.vy, msg.vz)
            elif kind == "COMMAND_LONG":
                fd.commands[str(msg.command)] += 1
            elif kind in ("ADSB_VEHICLE", "GLOBAL_POSITION_INT") and origin is not None:
                if kind == "GLOBAL_POSITION_INT" and src == 1:
                    continue
                lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
                alt = (msg.altitude if kind == "ADSB_VEHICLE" else msg.alt) * 1e-3
                n, e, d = origin.to_ned(lat, lon, alt)
                adsb = kind == "ADSB_VEHICLE"
                ident = tracks.adsb(msg.ICAO_address) if adsb else tracks.cooperative(src)
                fd.track(ident, "adsb" if adsb else "mavlink").rows.add(
                    t, float(n), float(e), float(d), math.nan, math.nan, 0.0
                )
    finally:
        conn.close()
    if bad:
        fd.notes.append(f"{bad} malformed MAVLink frames skipped")
    return fd


def read_ulog(path: Path) -> FlightData:
    try:
        from pyulog import ULog
    except ImportError as exc:  # pragma: no cover - analysis extra not installed
        raise LogError(
            "reading .ulg needs pyulog: pip install 'drone-safety-companion[analysis]'"
        ) from exc
    fd = FlightData("ulog", path)
    wanted = [
        "vehicle_local_position",
        "trajectory_setpoint",
        "transponder_report",
        "vehicle_command",
        "vehicle_local_position_setpoint",
    ]
    try:
        ulog = ULog(str(path), wanted)
    except Exception as exc:  # pyulog raises various errors on damaged files
        raise LogError(f"{path}: not a readable PX4 ULog: {exc}") from exc
    if ulog.file_corruption:
        fd.damage.append(f"{path.name}: pyulog found corrupt data and skipped it")
    topics = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    t0 = ulog.start_timestamp
    lp = topics.get("vehicle_local_position")
    ref: LocalFrame | None = None
    if lp is not None:
        t = (lp["timestamp"] - t0) * 1e-6
        for i in range(len(t)):
            fd.own.add(float(t[i]), *(float(lp[k][i]) for k in ("x", "y", "z", "vx", "vy", "vz")))
        if "ref_lat" in lp and len(lp["ref_lat"]):
            ref = LocalFrame(
                float(lp["ref_lat"][-1]), float(lp["ref_lon"][-1]), float(lp["ref_alt"][-1])
            )
        fd.n_records += len(t)
    sp = topics.get("trajectory_setpoint")
    if sp is not None:
        t = (sp["timestamp"] - t0) * 1e-6
        for i in range(len(t)):
            fd.cmd.add(
                float(t[i]), *[math.nan] * 3, *(float(sp[f"velocity[{k}]"][i]) for k in range(3))
            )
    else:
        fd.notes.append("no trajectory_setpoint topic: no setpoints in this log")
    tr = topics.get("transponder_report")
    if tr is not None and len(tr["timestamp"]) and ref is not None:
        t = (tr["timestamp"] - t0) * 1e-6
        invalid = 0
        for i in range(len(t)):
            if int(tr["icao_address"][i]) == 0 or (tr["lat"][i] == 0 and tr["lon"][i] == 0):
                invalid += 1
                continue
            n, e, d = ref.to_ned(float(tr["lat"][i]), float(tr["lon"][i]), float(tr["altitude"][i]))
            fd.track(tracks.adsb(int(tr["icao_address"][i])), "adsb").rows.add(
                float(t[i]), float(n), float(e), float(d), math.nan, math.nan, 0.0
            )
        if invalid:
            fd.notes.append(
                f"{invalid} transponder_report message(s) without a valid address or "
                "position skipped"
            )
    elif tr is not None:
        fd.notes.append("transponder_report is present but empty: no traffic recorded")
    else:
        fd.notes.append("no transponder_report topic: no traffic in this log")
    vc = topics.get("vehicle_command")
    if vc is not None:
        for c in vc["command"]:
            fd.commands[str(int(c))] += 1
    return fd
