"""MAVLink ⇄ domain events for the companion (docs/design.md §5): the product's message contract.

The product's other pymavlink users are the links beside it (the MAVSDK backend, the
`.tlog` writer) and the PX4 mode numbers; decoding and encoding of what the companion
reads and sends happen here only.

Decoding turns datagrams into typed events with every refusal counted by reason: own state
(LOCAL_POSITION_NED), the NED origin (GPS_GLOBAL_ORIGIN, else HOME_POSITION), vehicle
status (HEARTBEAT: PX4 or ArduPilot, EXTENDED_SYS_STATE), neighbor reports (ADSB_VEHICLE;
OPEN_DRONE_ID_LOCATION; UTM_GLOBAL_POSITION; GLOBAL_POSITION_INT of other systems),
neighbor identities (OPEN_DRONE_ID_BASIC_ID) and upstream velocity setpoints. Encoding
builds what the companion sends.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import zlib
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as M

from companion.config import LinkConfig, TrafficConfig
from companion.core import tracks
from companion.core.report import SIGMAS_PER_ACCURACY, NeighborReport
from companion.link import px4
from companion.link.ardupilot import CopterMode
from companion.link.fastcodec import SETPOINT, decode_datagram, encode, pack
from companion.placement import Origin, Placement

Arr = NDArray[np.float64]
MavMessage = Any  # pymavlink messages are untyped

VELOCITY_ONLY_MASK = 0b0000_1101_1100_0111  # ignore position, acceleration, yaw, yaw rate
_IGNORE_VEL = 0b111000
_AUTOPILOT_PX4: int = M.MAV_AUTOPILOT_PX4
_AUTOPILOT_ARDUPILOT: int = M.MAV_AUTOPILOT_ARDUPILOTMEGA
_CALLSIGNS_MAX = 1024
_NEW_STREAM_MAX_LAG = 6_000_000  # one minute in signing-timestamp units (10 µs)
# Remote ID's accuracy enums (MAV_ODID_HOR_ACC, _VER_ACC, _SPEED_ACC) as 95 % bounds;
# 0 is "unknown" (the configured default applies).
_NM = 1852.0
ODID_HOR_ACC_M = {
    1: 10 * _NM, 2: 4 * _NM, 3: 2 * _NM, 4: _NM, 5: 0.5 * _NM, 6: 0.3 * _NM, 7: 0.1 * _NM,
    8: 0.05 * _NM, 9: 30.0, 10: 10.0, 11: 3.0, 12: 1.0,
}  # fmt: skip
ODID_VER_ACC_M = {1: 150.0, 2: 45.0, 3: 25.0, 4: 10.0, 5: 3.0, 6: 1.0}
ODID_SPEED_ACC_MPS = {1: 10.0, 2: 3.0, 3: 1.0, 4: 0.3}
_ODID_ALT_UNKNOWN = -1000.0  # "if unknown: -1000 m"
_UTC_SANE_US = (1_577_836_800_000_000, 4_102_444_800_000_000)  # 2020-01-01 … 2100-01-01
_ODID_FUTURE_TOLERANCE_S = 2.0  # clocks (GNSS time at both ends) agree better than this
_UTM_NEEDED: int = (
    M.UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE
    | M.UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE
    | M.UTM_DATA_AVAIL_FLAGS_UAS_ID_AVAILABLE
)
# UTM's time is in µs, but the companion's UTC (SYSTEM_TIME) is known only to its link
# latency: the time half-width stated for every dated UTM report.
_UTM_TIME_HALF_S = 0.05


def _course_velocity(course_cdeg: float, speed_cmps: float, climb_cmps: float) -> Arr:
    """NED velocity (m/s) from a course over ground (centidegrees clockwise from true
    north), a ground speed and a climb rate (cm/s, up positive), as ADS-B and Remote ID
    state them."""
    hdg, hor = math.radians(course_cdeg / 100.0), speed_cmps / 100.0
    return np.array([hor * math.cos(hdg), hor * math.sin(hdg), -climb_cmps / 100.0])


def adsb_measured_s(traffic: TrafficConfig, t_rx_s: float, tslc_s: float) -> tuple[float, float]:
    """(measurement time, its half-width) of an ADS-B report received at t_rx_s: tslc counts
    whole seconds, so up to `adsb_hidden_latency_s` more is invisible; the report is dated
    in the middle of that (after the known `adsb_latency_s`) and the bound covers the
    other half."""
    half_s = 0.5 * traffic.adsb_hidden_latency_s
    return t_rx_s - tslc_s - traffic.adsb_latency_s - half_s, half_s


def parse_frames(
    mav: Any, data: bytes, *, whole: bool = True
) -> tuple[list[MavMessage], list[str]]:
    """The messages in `data` and the reasons for what was refused ("parse error: …",
    "truncated frame"). `whole`: `data` is a datagram of whole frames, so bytes left over
    are a truncated frame, dropped with the parser reset, and one bad datagram cannot
    corrupt the next; otherwise (a serial stream) the parser keeps them for the next call.
    A whole datagram of hot messages on an unsigned link is decoded by `fastcodec` (the
    same messages, `tests/test_fastcodec.py`), any other by pymavlink."""
    if whole and not mav.signing.secret_key:
        fast = decode_datagram(data)
        if fast is not None:
            return fast, []
    reasons: list[str] = []
    try:
        msgs = mav.parse_buffer(data) or []
    except M.MAVError as exc:
        reasons.append(f"parse error: {exc}")
        msgs = []
    if whole:
        if mav.buf_len() > 0:
            reasons.append("truncated frame")
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = M.HEADER_LEN_V1 + 2
    return msgs, reasons


@dataclass(frozen=True)
class OwnState:
    t_s: float  # receive time, companion clock
    p_ned_m: Arr
    v_ned_mps: Arr


@dataclass(frozen=True)
class VehicleStatus:
    """The vehicle's HEARTBEAT: armed, its custom mode and which autopilot speaks."""

    t_s: float
    armed: bool
    custom_mode: int
    autopilot: int = _AUTOPILOT_PX4
    vehicle_type: int = 2  # HEARTBEAT.type (MAV_TYPE_QUADROTOR)

    @property
    def ardupilot(self) -> bool:
        return self.autopilot == _AUTOPILOT_ARDUPILOT

    @property
    def offboard(self) -> bool:
        """Following our setpoints: OFFBOARD on PX4, GUIDED on ArduPilot."""
        if self.ardupilot:
            return self.custom_mode == CopterMode.GUIDED
        return px4.main_mode(self.custom_mode) == px4.MAIN_OFFBOARD

    @property
    def mission(self) -> bool:
        """Flying its own mission: AUTO.MISSION on PX4, AUTO on ArduPilot."""
        if self.ardupilot:
            return self.custom_mode == CopterMode.AUTO
        return (px4.main_mode(self.custom_mode), px4.sub_mode(self.custom_mode)) == (
            px4.MAIN_AUTO,
            px4.SUB_AUTO_MISSION,
        )

    def request_for(self, custom_mode: int) -> tuple[int, int]:
        """MAV_CMD_DO_SET_MODE's (param2, param3) for a mode as this HEARTBEAT states one
        (how shield mode hands back the mode it took over from)."""
        if self.ardupilot:
            return custom_mode, 0
        return px4.main_mode(custom_mode), px4.sub_mode(custom_mode)

    def mode_request(self, offboard: bool) -> tuple[int, int]:
        """MAV_CMD_DO_SET_MODE's (param2, param3) for our setpoints (`offboard`) or a hold:
        PX4 OFFBOARD / HOLD, ArduCopter GUIDED / LOITER."""
        if self.ardupilot:
            return (CopterMode.GUIDED if offboard else CopterMode.LOITER), 0
        main, sub = (px4.Mode.OFFBOARD if offboard else px4.Mode.HOLD).value
        return int(main), int(sub)


@dataclass(frozen=True)
class LandedState:
    t_s: float
    landed: bool


@dataclass(frozen=True)
class UpstreamSetpoint:
    t_s: float
    v_ned_mps: Arr


@dataclass(frozen=True)
class CommandAck:
    command: int
    result: int
    to_us: bool = False  # addressed to our component (COMMAND_ACK's target fields)


@dataclass(frozen=True)
class MissionCurrent:
    """MISSION_CURRENT: the item the autopilot flies to, and how many items it holds (0: no
    mission; None: not stated; ArduPilot leaves its home, item 0, out)."""

    t_s: float
    seq: int
    total: int | None


@dataclass(frozen=True)
class MissionCount:
    """MISSION_COUNT addressed to us: the mission being downloaded has `count` items."""

    count: int


@dataclass(frozen=True)
class MissionItem:
    """A downloaded MISSION_ITEM_INT: its command and, for a global frame with a position
    (not 0, 0: "here" for ArduPilot's TAKEOFF, LAND, LOITER), where: latitude, longitude,
    altitude and whether that is above home (`Placement.locate_item` places it)."""

    seq: int
    command: int
    where: tuple[float, float, float, bool] | None


@dataclass(frozen=True)
class Identity:
    """A Remote ID track's declared UAS ID (OPEN_DRONE_ID_BASIC_ID), as text."""

    track_id: str
    uas_id: str
    id_type: int = 0  # MAV_ODID_ID_TYPE
    ua_type: int = 0  # MAV_ODID_UA_TYPE


Event = (
    OwnState
    | Origin
    | VehicleStatus
    | LandedState
    | NeighborReport
    | Identity
    | UpstreamSetpoint
    | CommandAck
    | MissionCurrent
    | MissionCount
    | MissionItem
)
_MISSION_RELATIVE = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT)
_MISSION_AMSL = (M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL)


def signing_state(key: bytes, link_id: int, timestamp: int) -> Any:
    """pymavlink's signing state for one link: signs what is sent with `link_id`, refuses
    every received frame that is unsigned, badly signed or replayed (no unsigned message is
    allowed: every one the companion reads feeds the control)."""
    st = M.MAVLinkSigning()
    st.secret_key = key
    st.link_id = link_id
    st.timestamp = timestamp
    st.sign_outgoing = True
    return st


class VerifyingMAVLink(M.MAVLink):  # type: ignore[misc]
    """pymavlink's parser with a signature check that verifies the HMAC first.

    pymavlink's own `check_signature` records a stream's timestamp before it compares the
    signature, so a single forged frame with a far-future timestamp locks that stream out
    for good; here nothing about a frame is believed until its signature is right.
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        st = self.signing
        tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        ts = tlow + (thigh << 32)
        digest = hashlib.sha256(st.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return False
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = st.stream_timestamps.get(stream)
        if last is not None and ts <= last:
            return False  # replayed or reordered
        if last is None and ts + _NEW_STREAM_MAX_LAG < st.timestamp:
            return False  # a new stream more than a minute behind us (MAVLink signing rule)
        st.stream_timestamps[stream] = ts
        st.timestamp = max(st.timestamp, ts)
        return True


class Decoder:
    """Parses datagrams from one link; `received` counts accepted kinds, `rejected` refusals
    by reason.

    After each `decode`: `frames` holds the bytes of the frames that were accepted (good
    CRC and, with `signing`, a good signature) — what the flight log keeps — and
    `from_peer` whether one of them came from the link's expected system (the vehicle's
    system and component, or the upstream system): only such a frame may pin a reply address.
    """

    def __init__(
        self,
        link: LinkConfig,
        traffic: TrafficConfig,
        upstream: bool = False,
        stream: bool = False,
        signing: Any = None,
        placement: Placement | None = None,
    ) -> None:
        self.link = link
        self.stream = stream  # byte stream (TCP, serial): keep partial frames between reads
        self.traffic = traffic
        self.upstream = upstream
        self.mav = M.MAVLink(None) if signing is None else VerifyingMAVLink(None)
        self.mav.robust_parsing = True
        if signing is not None:
            self.mav.signing = signing
        self.rejected: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        # The frame, home altitude, own position and UTC offset this link states and places
        # traffic with: the runtime's for the vehicle link (`CompanionCore.placement`).
        self.placement = placement or Placement(traffic)
        # ADS-B callsigns by track id (what the operator reads), the newest _CALLSIGNS_MAX
        self.callsigns: dict[str, str] = {}
        self.frames: list[bytes] = []
        self.from_peer = False
        self._own_rid = (
            tracks.remote_id(traffic.own_remote_id.encode()) if traffic.own_remote_id else ""
        )

    def _is_peer(self, msg: MavMessage) -> bool:
        if self.upstream:
            return bool(msg.get_srcSystem() == self.link.upstream_sysid)
        return bool(
            msg.get_srcSystem() == self.link.vehicle_sysid
            and msg.get_srcComponent() == self.link.vehicle_compid
        )

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def decode(self, data: bytes, t_rx_s: float) -> list[Event]:
        """Events in received bytes. A datagram holds whole frames: a truncated tail is
        counted and dropped so one bad datagram cannot corrupt the next. An unsigned link's
        datagram of hot messages is decoded by `fastcodec`, any other by pymavlink
        (`parse_frames`)."""
        msgs, refused = parse_frames(self.mav, data, whole=not self.stream)
        for reason in refused:
            self._reject("parse error" if reason.startswith("parse error") else reason)
        events: list[Event] = []
        self.frames = []
        self.from_peer = False
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                sig = "signature" in str(getattr(msg, "reason", ""))
                self._reject("unsigned or badly signed frame" if sig else "malformed frame")
                continue
            self.frames.append(bytes(msg.get_msgbuf()))
            self.from_peer = self.from_peer or self._is_peer(msg)
            self.received[kind] += 1
            try:
                ev = self._event(kind, msg, t_rx_s)
            except (ValueError, TypeError, OverflowError):
                self._reject(f"invalid {kind} fields")
                continue
            if ev is not None:
                events.append(ev)
        return events

    def _event(self, kind: str, msg: MavMessage, t: float) -> Event | None:
        if self.upstream:
            return self._upstream(kind, msg, t)
        src = msg.get_srcSystem()
        from_vehicle = (
            src == self.link.vehicle_sysid and msg.get_srcComponent() == self.link.vehicle_compid
        )
        if kind == "ADSB_VEHICLE":
            return self._adsb(msg, t) if self.traffic.adsb else None
        if kind == "GLOBAL_POSITION_INT" and src != self.link.vehicle_sysid:
            return self._cooperative(msg, t) if self.traffic.cooperative else None
        if kind == "OPEN_DRONE_ID_LOCATION":
            return self._remote_id(msg, t) if self.traffic.remote_id else None
        if kind == "OPEN_DRONE_ID_BASIC_ID":
            return self._basic_id(msg) if self.traffic.remote_id else None
        if kind == "UTM_GLOBAL_POSITION":
            if src == self.link.vehicle_sysid:  # PX4 streams its own (UAS ID: its GUID)
                self._reject("UTM: own vehicle")
                return None
            return self._utm(msg, t) if self.traffic.utm else None
        if not from_vehicle:
            return None
        if kind == "LOCAL_POSITION_NED":
            p = np.array([msg.x, msg.y, msg.z], dtype=float)
            v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            if not (np.isfinite(p).all() and np.isfinite(v).all()):
                self._reject("non-finite own state")
                return None
            self.placement.own_p_ned_m = p
            return OwnState(t, p, v)
        if kind in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION"):
            lat, lon = msg.latitude * 1e-7, msg.longitude * 1e-7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self._reject("origin out of range")
                return None
            origin = Origin(lat, lon, msg.altitude * 1e-3, kind)
            self.placement.set_origin(origin)
            return origin
        if kind == "HEARTBEAT":
            if msg.autopilot == M.MAV_AUTOPILOT_INVALID:
                return None
            return VehicleStatus(
                t,
                bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED),
                int(msg.custom_mode),
                int(msg.autopilot),
                int(msg.type),
            )
        if kind == "EXTENDED_SYS_STATE":
            return LandedState(
                t, msg.landed_state in (M.MAV_LANDED_STATE_ON_GROUND, M.MAV_LANDED_STATE_UNDEFINED)
            )
        if kind == "COMMAND_ACK":
            return CommandAck(int(msg.command), int(msg.result), self._to_us(msg))
        if kind == "MISSION_CURRENT":
            total = getattr(msg, "total", 0)  # MAVLink 2 extension: 0 not said, 65535 none
            return MissionCurrent(t, int(msg.seq), None if total == 0 else total % 65535)
        if kind in ("MISSION_COUNT", "MISSION_ITEM_INT"):
            return self._mission(kind, msg)
        if kind == "SYSTEM_TIME":
            self._utc_from_vehicle(int(msg.time_unix_usec), t)
            return None
        return None

    def _to_us(self, msg: MavMessage) -> bool:
        """Addressed to our component (target fields; absent ones count as not)."""
        target = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
        return bool(target == (self.link.vehicle_sysid, self.link.own_compid))

    def _mission(self, kind: str, msg: MavMessage) -> Event | None:
        """The mission download's answers, when addressed to us and about the mission."""
        if not self._to_us(msg) or msg.mission_type != M.MAV_MISSION_TYPE_MISSION:
            return None
        if kind == "MISSION_COUNT":
            return MissionCount(int(msg.count))
        where = None
        if msg.frame in (*_MISSION_RELATIVE, *_MISSION_AMSL) and (msg.x, msg.y) != (0, 0):
            lat, lon, z = msg.x * 1e-7, msg.y * 1e-7, float(msg.z)
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(z)):
                self._reject("mission item out of range")
                return None
            where = (lat, lon, z, msg.frame in _MISSION_RELATIVE)
        return MissionItem(int(msg.seq), int(msg.command), where)

    def _utc_from_vehicle(self, time_unix_us: int, t: float) -> None:
        """The autopilot's UTC (GNSS time) as the Remote ID clock: it overrides the host's,
        which a companion computer without NTP may not have. 0 means unknown."""
        if time_unix_us == 0:
            return
        if not _UTC_SANE_US[0] <= time_unix_us <= _UTC_SANE_US[1]:
            self._reject("SYSTEM_TIME out of range")
            return
        self.placement.utc_offset_s = time_unix_us * 1e-6 - t

    def _position(self, lat_e7: int, lon_e7: int, alt_mm: int) -> Arr | None:
        """`locate` for MAVLink units (1e-7 deg, mm AMSL); refusals counted."""
        p = self.placement.locate(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)
        if isinstance(p, str):
            self._reject(p)
            return None
        return p

    def _adsb(self, msg: MavMessage, t: float) -> NeighborReport | None:
        icao = int(msg.ICAO_address)
        if icao == 0 or icao > 0xFFFFFF:
            self._reject("invalid ICAO address")
            return None
        if icao == self.traffic.own_icao:
            self._reject("own ICAO address")
            return None
        need = M.ADSB_FLAGS_VALID_COORDS | M.ADSB_FLAGS_VALID_ALTITUDE
        if msg.flags & need != need:
            self._reject("coordinates or altitude not valid")
            return None
        p = self._position(msg.lat, msg.lon, msg.altitude)
        if p is None:
            return None
        v = None
        if msg.flags & M.ADSB_FLAGS_VALID_VELOCITY and msg.flags & M.ADSB_FLAGS_VALID_HEADING:
            climb = msg.ver_velocity if msg.flags & M.ADSB_FLAGS_VERTICAL_VELOCITY_VALID else 0
            v = _course_velocity(msg.heading, msg.hor_velocity, climb)
        # A pressure altitude may be off the geometric height by the QNH error: vertically only.
        alt_err = (
            self.traffic.pressure_altitude_extra_m
            if msg.altitude_type == M.ADSB_ALTITUDE_TYPE_PRESSURE_QNH
            else 0.0
        )
        t_meas, half = adsb_measured_s(self.traffic, t, float(msg.tslc))
        if msg.flags & M.ADSB_FLAGS_VALID_CALLSIGN:
            self._callsign(tracks.adsb(icao), msg.callsign)
        return NeighborReport(
            tracks.adsb(icao),
            t_meas,
            p,
            v,
            self.traffic.adsb_accuracy_m,
            "adsb",
            self.traffic.adsb_velocity_accuracy_mps,
            half,
            alt_err,
            self.traffic.speed_max("adsb", int(msg.emitter_type)),
        )

    def _callsign(self, track_id: str, raw: str | bytes) -> None:
        """Keep a callsign as printable ASCII (hostile bytes cannot reach a STATUSTEXT)."""
        text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)
        callsign = "".join(c for c in text if c.isascii() and c.isprintable()).strip()
        if not callsign:
            return
        self.callsigns.pop(track_id, None)
        self.callsigns[track_id] = callsign[:8]
        if len(self.callsigns) > _CALLSIGNS_MAX:
            del self.callsigns[next(iter(self.callsigns))]

    def _cooperative(self, msg: MavMessage, t: float) -> NeighborReport | None:
        p = self._position(msg.lat, msg.lon, msg.alt)
        if p is None:
            return None
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float) / 100.0
        return NeighborReport(
            tracks.cooperative(msg.get_srcSystem()),
            t,
            p,
            v,
            self.traffic.cooperative_accuracy_m,
            "mavlink",
            self.traffic.cooperative_velocity_accuracy_mps,
            speed_max_mps=self.traffic.speed_max("mavlink"),
        )

    def _remote_id(self, msg: MavMessage, t: float) -> NeighborReport | None:
        """OPEN_DRONE_ID_LOCATION as a Remote ID receiver (or the autopilot) forwards it
        (ASTM F3411 via MAVLink): its stated accuracies become the report's 95 % radii, its
        timestamp (seconds after the UTC hour) an age on the companion's clock."""
        ident = bytes(msg.id_or_mac).rstrip(b"\0")
        if not ident:
            self._reject("remote ID: no id_or_mac (own or unidentified)")
            return None
        if tracks.remote_id(ident) == self._own_rid:
            self._reject("remote ID: own transmitter")
            return None
        if msg.latitude == 0 and msg.longitude == 0:
            self._reject("remote ID: position unknown")
            return None
        tr = self.traffic
        geo, baro = float(msg.altitude_geodetic), float(msg.altitude_barometric)
        accuracy = ODID_HOR_ACC_M.get(int(msg.horizontal_accuracy)) or tr.remote_id_accuracy_m
        alt_err = 0.0
        if math.isfinite(geo) and geo > _ODID_ALT_UNKNOWN:
            alt_amsl = geo - tr.geoid_height_m
            vertical = ODID_VER_ACC_M.get(int(msg.vertical_accuracy), tr.remote_id_accuracy_m)
            accuracy = max(accuracy, vertical)
        elif math.isfinite(baro) and baro > _ODID_ALT_UNKNOWN:
            alt_amsl = baro
            alt_err = tr.remote_id_baro_extra_m  # against 1013.25 hPa: vertically only
            baro_acc = ODID_VER_ACC_M.get(int(msg.barometer_accuracy), tr.remote_id_accuracy_m)
            accuracy = max(accuracy, baro_acc)  # the barometer's own noise, as for geodetic
        else:
            self._reject("remote ID: altitude unknown")
            return None
        p = self.placement.locate(msg.latitude * 1e-7, msg.longitude * 1e-7, alt_amsl)
        if isinstance(p, str):
            self._reject(p)
            return None
        v = None
        if msg.direction <= 35999 and msg.speed_horizontal < 25500:
            climb = msg.speed_vertical if abs(msg.speed_vertical) < 6300 else 0
            v = _course_velocity(msg.direction, msg.speed_horizontal, climb)
        speed_acc = (
            ODID_SPEED_ACC_MPS.get(int(msg.speed_accuracy)) or tr.remote_id_velocity_accuracy_mps
        )
        age = self._odid_age(float(msg.timestamp), int(msg.timestamp_accuracy), t)
        if age is None:
            return None
        age_s, half_s = age
        return NeighborReport(
            tracks.remote_id(ident), t - age_s, p, v, accuracy, "remote_id", speed_acc, half_s,
            alt_err, self.traffic.speed_max("remote_id"),
        )  # fmt: skip

    def _basic_id(self, msg: MavMessage) -> Identity | None:
        """OPEN_DRONE_ID_BASIC_ID: the UAS ID (serial number, registration) of a Remote ID
        transmitter, named by its id_or_mac like its LOCATION messages."""
        ident = bytes(msg.id_or_mac).rstrip(b"\0")
        uas = bytes(msg.uas_id).rstrip(b"\0")
        if not ident or not uas or msg.id_type == M.MAV_ODID_ID_TYPE_NONE:
            self._reject("remote ID: basic ID without id_or_mac or UAS ID")
            return None
        if tracks.remote_id(ident) == self._own_rid:
            return None
        return Identity(
            tracks.remote_id(ident), tracks.text_id(uas), int(msg.id_type), int(msg.ua_type)
        )

    def _utm(self, msg: MavMessage, t: float) -> NeighborReport | None:
        """UTM_GLOBAL_POSITION: position (WGS-84 ellipsoid height), velocity and their 1-σ
        accuracies (as 95 % radii), the time of applicability (UNIX µs) as an age. The next
        waypoint (intent) is not used: the prediction assumes only bounded acceleration."""
        flags = int(msg.flags)
        if flags & _UTM_NEEDED != _UTM_NEEDED:
            self._reject("UTM: position, altitude or UAS ID not available")
            return None
        uas = bytes(msg.uas_id).rstrip(b"\0")
        if not uas:
            self._reject("UTM: empty UAS ID")
            return None
        tr = self.traffic
        p = self.placement.locate(
            msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3 - tr.geoid_height_m
        )
        if isinstance(p, str):
            self._reject(p)
            return None
        sigma_m = max(int(msg.h_acc), int(msg.v_acc)) * 1e-3
        accuracy = SIGMAS_PER_ACCURACY * sigma_m if msg.h_acc > 0 else tr.utm_accuracy_m
        v = None
        if flags & M.UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE:
            vz = msg.vz if flags & M.UTM_DATA_AVAIL_FLAGS_VERTICAL_VELO_AVAILABLE else 0
            v = np.array([msg.vx, msg.vy, vz], dtype=float) / 100.0
        v_acc = (
            SIGMAS_PER_ACCURACY * msg.vel_acc / 100.0
            if msg.vel_acc > 0
            else tr.utm_velocity_accuracy_mps
        )
        if flags & M.UTM_DATA_AVAIL_FLAGS_TIME_VALID and self.placement.utc_offset_s is not None:
            age_s = t + self.placement.utc_offset_s - int(msg.time) * 1e-6
            if age_s < -_ODID_FUTURE_TOLERANCE_S:
                self._reject("UTM: time in the future")
                return None
            age_s, half_s = max(age_s, 0.0), _UTM_TIME_HALF_S
        else:
            age_s = half_s = tr.remote_id_unknown_age_s
        return NeighborReport(
            tracks.utm(uas), t - age_s, p, v, accuracy, "utm", v_acc, half_s,
            speed_max_mps=self.traffic.speed_max("utm"),
        )  # fmt: skip

    def _odid_age(self, timestamp_s: float, accuracy: int, t: float) -> tuple[float, float] | None:
        """(age, half-width of its uncertainty) of a Remote ID timestamp received at t. The
        stamp is cut to tenths (ASTM F3411), so the position's time lies in [stamp, stamp +
        0.1 s): dated at the middle, ± 0.05 s plus the stated MAV_ODID_TIME_ACC (k × 0.1 s)."""
        tr = self.traffic
        if self.placement.utc_offset_s is None or not (
            0.0 <= timestamp_s < 3600.0
        ):  # 0xFFFF: unknown
            return tr.remote_id_unknown_age_s, tr.remote_id_unknown_age_s
        age = ((t + self.placement.utc_offset_s) % 3600.0 - timestamp_s) % 3600.0
        if age > 1800.0:  # behind us on the dial: a time stamp from the future
            age -= 3600.0
        if age < -_ODID_FUTURE_TOLERANCE_S:
            self._reject("remote ID: timestamp in the future")
            return None
        half = 0.05 + 0.1 * (accuracy if 1 <= accuracy <= 15 else 0)
        return max(age - 0.05, 0.0), half

    def _upstream(self, kind: str, msg: MavMessage, t: float) -> Event | None:
        if kind != "SET_POSITION_TARGET_LOCAL_NED":
            return None
        if msg.get_srcSystem() != self.link.upstream_sysid:
            self._reject("upstream setpoint from unexpected system")
            return None
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED or msg.type_mask & _IGNORE_VEL:
            self._reject("upstream setpoint is not a LOCAL_NED velocity")
            return None
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if not np.isfinite(v).all():
            self._reject("non-finite upstream setpoint")
            return None
        return UpstreamSetpoint(t, v)


class Encoder:
    """Messages the companion sends, as the onboard computer of the vehicle's system; each
    frame takes the link's next sequence number. A hot message of an unsigned link is packed
    by `fastcodec` (the same bytes; the setpoint from its values, without a message object),
    every other frame by pymavlink."""

    def __init__(self, link: LinkConfig, signing: Any = None) -> None:
        self.link = link
        self.mav = M.MAVLink(None, srcSystem=link.vehicle_sysid, srcComponent=link.own_compid)
        if signing is not None:
            self.mav.signing = signing

    def _pack(self, msg: MavMessage) -> bytes:
        out = pack(msg, self.mav)
        self._next_seq()
        return out

    def _next_seq(self) -> None:
        self.mav.seq = (self.mav.seq + 1) % 256

    def heartbeat(self) -> bytes:
        return self._pack(
            self.mav.heartbeat_encode(
                M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
            )
        )

    def velocity_setpoint(self, t_s: float, v_ned_mps: Arr) -> bytes:
        vx, vy, vz = (float(x) for x in v_ned_mps)
        values = (
            int(t_s * 1000) & 0xFFFFFFFF, self.link.vehicle_sysid, self.link.vehicle_compid,
            M.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY_MASK, 0.0, 0.0, 0.0, vx, vy, vz,
            0.0, 0.0, 0.0, 0.0, 0.0,
        )  # fmt: skip
        if self.mav.signing.sign_outgoing:
            return self._pack(self.mav.set_position_target_local_ned_encode(*values))
        out = encode(SETPOINT, values, self.mav.srcSystem, self.mav.srcComponent, self.mav.seq)
        self._next_seq()
        return out

    def statustext(self, severity: int, text: str) -> bytes:
        return self._pack(self.mav.statustext_encode(severity, text.encode()[:50]))

    def _command(self, command: int, *params: float) -> bytes:
        """COMMAND_LONG `command` to the vehicle, its params after the given ones 0."""
        p = [*params, *[0.0] * (7 - len(params))]
        msg = self.mav.command_long_encode(
            self.link.vehicle_sysid, self.link.vehicle_compid, command, 0, *p
        )
        return self._pack(msg)

    def set_mode(self, param2: int, param3: int = 0) -> bytes:
        """MAV_CMD_DO_SET_MODE with a custom mode (`VehicleStatus.mode_request`)."""
        return self._command(
            M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2, param3
        )

    def mission_request_list(self) -> bytes:
        """MISSION_REQUEST_LIST: start a download of the vehicle's mission."""
        msg = self.mav.mission_request_list_encode(
            self.link.vehicle_sysid, self.link.vehicle_compid, M.MAV_MISSION_TYPE_MISSION
        )
        return self._pack(msg)

    def mission_request_item(self, seq: int) -> bytes:
        """MISSION_REQUEST_INT for item `seq` of the download."""
        msg = self.mav.mission_request_int_encode(
            self.link.vehicle_sysid, self.link.vehicle_compid, seq, M.MAV_MISSION_TYPE_MISSION
        )
        return self._pack(msg)

    def mission_ack(self) -> bytes:
        """MISSION_ACK (accepted): the download is complete."""
        msg = self.mav.mission_ack_encode(
            self.link.vehicle_sysid, self.link.vehicle_compid, M.MAV_MISSION_ACCEPTED,
            M.MAV_MISSION_TYPE_MISSION,
        )  # fmt: skip
        return self._pack(msg)

    def request_origin(self) -> list[bytes]:
        """GPS_GLOBAL_ORIGIN and HOME_POSITION, once each (MAV_CMD_REQUEST_MESSAGE)."""
        ids = (M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, M.MAVLINK_MSG_ID_HOME_POSITION)
        return [self._command(M.MAV_CMD_REQUEST_MESSAGE, float(i)) for i in ids]

    def message_interval(self, msg_id: int, rate_hz: float) -> bytes:
        """MAV_CMD_SET_MESSAGE_INTERVAL: message `msg_id` at `rate_hz`."""
        return self._command(M.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), 1e6 / rate_hz)

    def data_stream(self, stream_id: int, rate_hz: float) -> bytes:
        """REQUEST_DATA_STREAM (ArduPilot's stream groups): start stream `stream_id`."""
        msg = self.mav.request_data_stream_encode(
            self.link.vehicle_sysid, self.link.vehicle_compid, stream_id, round(rate_hz), 1
        )
        return self._pack(msg)

    def collision(
        self,
        heard_as: list[str],
        threat_level: int,
        t_cpa_s: float,
        d_hor_m: float,
        d_alt_m: float,
    ) -> bytes:
        """COLLISION for a track heard under the identities `heard_as`: by ICAO address (src
        ADSB) if one is ADS-B — ArduPilot's ground stations match COLLISION to the ADS-B
        marker of that address, as AP_Avoidance's own — else a cooperative one by system id,
        else by the CRC-32 of the first identity's name (src GLOBAL_POSITION_INT, the
        nearest MAV_COLLISION_SRC there is; Remote ID, UTM and fleet tracks)."""
        order = {"icao": 0, "sys": 1}
        track_id = min(heard_as, key=lambda i: order.get(tracks.parse(i)[0], 2))
        kind, name = tracks.parse(track_id)  # a split track reports its address
        if kind == "icao":
            src, ident = M.MAV_COLLISION_SRC_ADSB, int(name, 16)
        elif kind == "sys":
            src, ident = M.MAV_COLLISION_SRC_MAVLINK_GPS_GLOBAL_INT, int(name)
        else:
            src, ident = M.MAV_COLLISION_SRC_MAVLINK_GPS_GLOBAL_INT, zlib.crc32(name.encode())
        msg = self.mav.collision_encode(
            src,
            ident,
            M.MAV_COLLISION_ACTION_MOVE_HORIZONTALLY,
            threat_level,
            float(t_cpa_s),
            float(d_alt_m),
            float(d_hor_m),
        )
        return self._pack(msg)


SEVERITY_INFO = M.MAV_SEVERITY_INFO
SEVERITY_WARNING = M.MAV_SEVERITY_WARNING
SEVERITY_NOTICE = M.MAV_SEVERITY_NOTICE
SEVERITY_CRITICAL = M.MAV_SEVERITY_CRITICAL
THREAT_NONE = M.MAV_COLLISION_THREAT_LEVEL_NONE
THREAT_LOW = M.MAV_COLLISION_THREAT_LEVEL_LOW
THREAT_HIGH = M.MAV_COLLISION_THREAT_LEVEL_HIGH
