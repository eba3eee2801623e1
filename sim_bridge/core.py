"""The simulator's world and its MAVLink face, stepped explicitly.

`SimBridge.receive(data)` takes MAVLink bytes from any client; `SimBridge.step(dt)` advances
the truth model and returns the MAVLink packets due in that interval. The UDP server
(real time) and the lockstep harness both drive this class, so both use the same encode and
decode path. Frames: local NED about the configured home; geodesy by companion.geodesy.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

from companion.config import VehicleConfig
from companion.core.report import SIGMAS_PER_ACCURACY, NeighborReport
from companion.core.vehicle import PointMassVehicle, clip_setpoint
from companion.geodesy import LocalFrame
from companion.link import px4
from companion.link.ardupilot import CopterMode
from companion.link.codec import (
    ODID_HOR_ACC_M,
    ODID_SPEED_ACC_MPS,
    ODID_VER_ACC_M,
    VerifyingMAVLink,
    parse_frames,
    signing_state,
)
from companion.link.fastcodec import pack
from companion.link.px4 import Mode
from companion.link.signing import wall_timestamp
from sim_bridge.cascade import CascadeVehicle
from sim_bridge.intruders import IntruderMotion
from sim_bridge.mission import NAV_TAKEOFF, NAV_WAYPOINT, MissionServer, target_ned_m
from sim_bridge.reports import ReportGenerator
from sim_bridge.scenario import IntruderSpec, Scenario
from sim_bridge.truth import TruthRow, TruthWriter

Arr = NDArray[np.float64]
M = mavlink
MavMessage = Any  # pymavlink messages are untyped

SYSID = 1
UTC0_S = 1_800_000_000.0  # 2027-01-15T08:00:00Z: lockstep's fixed UTC at t = 0
COMPID = 1
UTM_RELAY_SYSID = 251  # the UTM client that relays other aircraft's UTM_GLOBAL_POSITION
_TAKEOFF_DEFAULT_M = 2.5
_CLIMB_MPS = 1.5
_LAND_MPS = 1.0
# ArduCopter's modes as the simulator's own: GUIDED follows setpoints (OFFBOARD), LOITER and
# BRAKE hold, POSHOLD/ALT_HOLD/STABILIZE are the pilot's; and how each of ours is shown.
_COPTER_MODES: dict[int, Mode] = {
    CopterMode.GUIDED: Mode.OFFBOARD,
    CopterMode.LOITER: Mode.HOLD,
    CopterMode.BRAKE: Mode.HOLD,
    CopterMode.POSHOLD: Mode.POSCTL,
    CopterMode.ALT_HOLD: Mode.POSCTL,
    CopterMode.STABILIZE: Mode.POSCTL,
    CopterMode.LAND: Mode.LAND,
    CopterMode.AUTO: Mode.MISSION,
}
_COPTER_SHOWN = {
    Mode.OFFBOARD: CopterMode.GUIDED,
    Mode.HOLD: CopterMode.LOITER,
    Mode.POSCTL: CopterMode.POSHOLD,
    Mode.TAKEOFF: CopterMode.GUIDED,  # Copter takes off in GUIDED
    Mode.LAND: CopterMode.LAND,
    Mode.MISSION: CopterMode.AUTO,
}
_SETPOINT_FRESH_S = 0.5  # offboard may start only if a setpoint arrived this recently

# SET_POSITION_TARGET type_mask bits
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111000

DEFAULT_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 0.5,
    M.MAVLINK_MSG_ID_ALTITUDE: 2.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_UTM_GLOBAL_POSITION: 1.0,  # PX4 streams its own (onboard link: 1 Hz)
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
# ArduCopter streams only HEARTBEAT until asked (its SRn_* rates default to 0); it pushes
# HOME_POSITION and GPS_GLOBAL_ORIGIN once when its EKF has an origin. REQUEST_DATA_STREAM's
# groups as ArduPilot defines them, for the messages simulated here (MAV_DATA_STREAM id →
# members); EXTENDED_SYS_STATE and ALTITUDE only by SET_MESSAGE_INTERVAL (a simplification).
_COPTER_STREAMS: dict[int, tuple[int, ...]] = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (
        M.MAVLINK_MSG_ID_SYS_STATUS,
        M.MAVLINK_MSG_ID_MISSION_CURRENT,
    ),
    M.MAV_DATA_STREAM_POSITION: (
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_SYSTEM_TIME,),
}


@dataclass
class SimCounters:
    """Everything the simulator refused or noticed, by reason."""

    rejected: Counter[str] = field(default_factory=Counter)
    received: Counter[str] = field(default_factory=Counter)
    setpoints: int = 0
    adsb_sent: int = 0
    offboard_losses: int = 0
    remote_id_sent: int = 0
    utm_sent: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "rejected": dict(self.rejected),
            "received": dict(self.received),
            "setpoints": self.setpoints,
            "adsb_sent": self.adsb_sent,
            "offboard_losses": self.offboard_losses,
            "remote_id_sent": self.remote_id_sent,
            "utm_sent": self.utm_sent,
        }


@dataclass
class _Neighbor:
    spec: IntruderSpec
    motion: IntruderMotion
    sources: list[tuple[str, ReportGenerator]]  # (announce, its reports), own source first
    mav: Any  # own MAVLink identity when announced as a cooperative system
    next_basic_id_s: float = 0.0  # Remote ID's BASIC_ID, once a second
    next_event_s: float = 0.0  # nothing to send before this (`SimBridge._adsb`)


def _course(v_ned_mps: Arr) -> tuple[int, int, int]:
    """(course over ground in centidegrees clockwise from north, ground speed, climb rate
    up positive, both cm/s) of a NED velocity: how ADS-B and Remote ID state it."""
    vn, ve, vd = (float(x) for x in v_ned_mps)
    course = round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) % 36000
    return course, round(math.hypot(vn, ve) * 100), round(-vd * 100)


def _padded(raw: bytes, n: int) -> list[int]:
    """An identity as a MAVLink uint8[n] field: cut to n bytes, NUL-padded."""
    return list(raw[:n].ljust(n, b"\0"))


def _enum_covering(bounds: dict[int, float], value: float) -> int:
    """The Remote ID accuracy enum with the smallest bound ≥ value (0, "unknown", if none)."""
    return min((k for k, m in bounds.items() if m >= value), key=bounds.__getitem__, default=0)


class SimBridge:
    """One simulated multicopter (sysid 1; PX4 or ArduCopter, `[sim] autopilot`) and the
    scenario's intruders."""

    def __init__(
        self,
        scenario: Scenario,
        vehicle: VehicleConfig | None = None,
        truth_path: Path | None = None,
        signing_key: bytes | None = None,
        logger: logging.Logger | None = None,
        utc0_s: float = UTC0_S,
    ) -> None:
        """`utc0_s`: the UTC (UNIX seconds) at simulated time 0 — what Remote ID time stamps
        are made from; fixed by default so that runs repeat, the wall clock in real time."""
        self.scenario = scenario
        self.utc0_s = utc0_s
        self.sim = scenario.sim
        wind = np.asarray(self.sim.wind_ned_mps, dtype=float)
        self._wind = wind if np.any(wind) else None
        self._frame = LocalFrame(self.sim.home_lat_deg, self.sim.home_lon_deg, self.sim.home_alt_m)
        self._log = logger or logging.getLogger(__name__)
        # The vehicle flown: the given model, scaled by the scenario's model mismatch.
        self.limits = self.sim.truth_vehicle(vehicle or VehicleConfig())
        start = np.asarray(scenario.own.start_ned_m, dtype=float)
        self.vehicle: PointMassVehicle | CascadeVehicle = (
            CascadeVehicle(self.limits, start)
            if self.sim.vehicle_model == "cascade"
            else PointMassVehicle(self.limits, start)
        )
        self.airborne = bool(start[2] < -0.5)
        self.armed = self.airborne
        self.mode = Mode.HOLD if self.airborne else Mode.POSCTL
        self.hold_ned_m = start.copy()
        self.t_s = 0.0
        self.counters = SimCounters()
        self.setpoint: tuple[str, Arr] | None = None
        self.setpoint_t_s = -math.inf
        self._guided_stopped = False  # ArduCopter: GUIDED's target timed out
        self._takeoff_target_d = start[2]
        self._landed_since_s: float | None = None
        self._mission_done = False  # the last item reached (ArduCopter holds in AUTO)
        self._rng = np.random.default_rng(self.sim.seed)
        self._gust = np.zeros(3)
        self.mav = VerifyingMAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self.mav.robust_parsing = True
        self._signing_key = signing_key
        if signing_key is not None:
            self._setup_signing(self.mav, signing_key)
        self.mission = MissionServer(self.mav, self._send)
        self._utm_relay = M.MAVLink(None, srcSystem=UTM_RELAY_SYSID, srcComponent=1)
        if signing_key is not None:
            self._setup_signing(self._utm_relay, signing_key)
        copter = self.sim.autopilot == "ardupilot"
        self.rates_hz = {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0} if copter else dict(DEFAULT_RATES_HZ)
        self._next_due: dict[int, float] = {mid: 0.0 for mid in self.rates_hz}
        # ADSB_VEHICLE: PX4 forwards its traffic; Copter sends it once its ADSB rate is set.
        self.adsb_out = not copter
        self._pending: list[bytes] = []
        if copter:  # the EKF's origin is set at start: pushed once
            for mid in (M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN):
                self._send(self._encode(mid))
        self.neighbors = [
            _Neighbor(
                spec,
                motion,
                [
                    (announce, ReportGenerator(spec.id, model, i + 1000 * j))
                    for j, (announce, model) in enumerate(spec.sources)
                ],
                self._neighbor_mav(spec),
            )
            for i, (spec, motion) in enumerate(
                zip(scenario.intruders, scenario.build_motions(), strict=True)
            )
        ]
        self.truth = TruthWriter(truth_path) if truth_path is not None else None

    # -- identities -------------------------------------------------------------------------
    def _setup_signing(self, mav: Any, key: bytes) -> None:
        """Sign what this identity sends, from the wall clock's signing timestamp (as an
        autopilot with GPS time does); refuse unsigned, badly signed and replayed frames."""
        mav.signing = signing_state(key, 0, wall_timestamp())

    def _neighbor_mav(self, spec: IntruderSpec) -> Any:
        if all(announce != "mavlink" for announce, _ in spec.sources):
            return None
        mav = M.MAVLink(None, srcSystem=spec.sysid, srcComponent=1)
        if self._signing_key is not None:
            self._setup_signing(mav, self._signing_key)
        return mav

    @property
    def mission_complete(self) -> bool:
        """The mission's last item was reached."""
        return self._mission_done

    # -- geodesy ----------------------------------------------------------------------------
    def geodetic(self, p_ned_m: Arr) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) of a local NED point."""
        n, e, d = np.asarray(p_ned_m, dtype=float).tolist()
        return self._frame.to_geodetic(n, e, d)

    def _truth_rows(self) -> list[TruthRow]:
        st = self.vehicle.state
        own = TruthRow("own", st.p_ned_m, st.v_ned_mps, self.mode.name, self.armed)
        nbs = [TruthRow(n.spec.id, n.motion.p_ned_m, n.motion.v_ned_mps) for n in self.neighbors]
        return [own, *nbs]

    # -- input ------------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        """Parse one datagram of MAVLink bytes; every refusal is counted with its reason.

        A datagram holds whole frames: bytes left over at its end are a truncated frame and
        are dropped, so one bad datagram cannot corrupt the next. An unsigned link's datagram
        of hot messages (the companion's setpoints and heartbeats) is decoded by the
        companion's `fastcodec` (`parse_frames`), any other by pymavlink.
        """
        msgs, refused = parse_frames(self.mav, data)
        for reason in refused:
            self.counters.rejected[reason[:60]] += 1
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                sig = "signature" in str(getattr(msg, "reason", ""))
                self.counters.rejected[
                    "unsigned or badly signed frame" if sig else "malformed frame"
                ] += 1
                continue
            self.counters.received[kind] += 1
            handler = _HANDLERS.get(kind)
            if handler is None:
                continue
            try:
                handler(self, msg)
            except (ValueError, TypeError, OverflowError) as exc:
                self._log.warning("rejected %s: %s", kind, exc)
                self.counters.rejected[f"invalid {kind} fields"] += 1

    def _for_us(self, msg: MavMessage) -> bool:
        if msg.target_system not in (0, SYSID):
            self.counters.rejected["wrong target system"] += 1
            return False
        return True

    def _ack(self, command: int, result: int, msg: MavMessage) -> None:
        self._send(
            self.mav.command_ack_encode(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_command(self, msg: MavMessage) -> None:
        if not self._for_us(msg):
            return
        cmd = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        p7 = msg.param7 if msg.get_type() == "COMMAND_LONG" else msg.z
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(cmd, self._arm(p[0] > 0.5, p[1] == 21196.0), msg)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[1]) and math.isfinite(p[2])):
                self._ack(cmd, M.MAV_RESULT_DENIED, msg)
                return
            self._ack(cmd, self._set_mode(int(p[1]), int(p[2])), msg)
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            self._ack(cmd, self._takeoff(p7), msg)
        elif cmd == M.MAV_CMD_NAV_LAND:
            self._ack(cmd, self._switch(Mode.LAND) if self.airborne else M.MAV_RESULT_DENIED, msg)
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = math.isfinite(p[0]) and math.isfinite(p[1])
            self._ack(cmd, self._set_interval(int(p[0]), p[1]) if ok else M.MAV_RESULT_DENIED, msg)
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            ok = math.isfinite(p[0])
            self._ack(cmd, self._request_message(int(p[0])) if ok else M.MAV_RESULT_DENIED, msg)
        elif cmd == M.MAV_CMD_MISSION_START:
            first = int(p[0]) if math.isfinite(p[0]) and p[0] > 0 else self._first_item()
            ok = self.armed and self.airborne and self.mission.set_current(first)
            self._ack(cmd, self._start_mission() if ok else M.MAV_RESULT_DENIED, msg)
        elif cmd == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            ok = math.isfinite(p[0]) and self.mission.set_current(int(p[0]))
            self._ack(cmd, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED, msg)
            if ok:
                self._mission_done = False
                self._send(self._encode(M.MAVLINK_MSG_ID_MISSION_CURRENT))
        else:
            self._ack(cmd, M.MAV_RESULT_UNSUPPORTED, msg)

    def _arm(self, arm: bool, force: bool) -> int:
        if arm:
            self.armed = True
            return M.MAV_RESULT_ACCEPTED
        if self.airborne and not force:
            return M.MAV_RESULT_DENIED
        self.armed = False
        return M.MAV_RESULT_ACCEPTED

    def _on_set_mode(self, msg: MavMessage) -> None:
        """SET_MODE (the older way, no ack): custom_mode as HEARTBEAT carries it."""
        if not self._for_us(msg):
            return
        custom = int(msg.custom_mode)
        if self.sim.autopilot == "ardupilot":
            self._set_mode(custom, 0)
        else:
            self._set_mode(px4.main_mode(custom), px4.sub_mode(custom))

    def _set_mode(self, main: int, sub: int) -> int:
        """DO_SET_MODE's param2, param3: PX4's (main, sub) or ArduCopter's mode number."""
        if self.sim.autopilot == "ardupilot":
            return self._set_copter_mode(main)
        mode = Mode.from_custom(main, sub)
        if mode is None:
            return M.MAV_RESULT_UNSUPPORTED
        if mode is Mode.OFFBOARD and self.t_s - self.setpoint_t_s > _SETPOINT_FRESH_S:
            self.statustext(M.MAV_SEVERITY_WARNING, "Offboard refused: no setpoint stream")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if mode is Mode.TAKEOFF:
            return self._takeoff(math.nan)
        if mode is Mode.MISSION:
            return self._start_mission()
        return self._switch(mode)

    def _set_copter_mode(self, number: int) -> int:
        """ArduCopter: GUIDED needs no setpoint stream first (it holds until one comes)."""
        mode = _COPTER_MODES.get(number)
        if mode is None:
            return M.MAV_RESULT_UNSUPPORTED
        if mode is Mode.OFFBOARD:
            self.hold_ned_m = self.vehicle.state.p_ned_m.copy()
            self.setpoint = None  # a target from before GUIDED is not followed
        if mode is Mode.MISSION:
            return self._start_mission()
        return self._switch(mode)

    def _first_item(self) -> int:
        """Where a mission starts: ArduPilot's item 0 is home, not flown."""
        return 1 if self.sim.autopilot == "ardupilot" and len(self.mission.items) > 1 else 0

    def _start_mission(self) -> int:
        """AUTO.MISSION / AUTO at the current item (a resumed mission continues there)."""
        if not self.mission.items or not self.airborne:
            self.statustext(M.MAV_SEVERITY_WARNING, "Mission rejected: no mission")
            return M.MAV_RESULT_DENIED
        if self.mission.current < self._first_item():
            self.mission.set_current(self._first_item())
        self._mission_done = False
        return self._switch(Mode.MISSION)

    def _switch(self, mode: Mode) -> int:
        self._guided_stopped = False
        if mode is Mode.HOLD or (mode is Mode.POSCTL and self.mode is not Mode.POSCTL):
            self.hold_ned_m = self.vehicle.state.p_ned_m.copy()
        self.mode = mode
        return M.MAV_RESULT_ACCEPTED

    def _takeoff(self, alt_amsl_m: float) -> int:
        if not self.armed:
            return M.MAV_RESULT_DENIED
        if math.isfinite(alt_amsl_m):
            target_d = -(alt_amsl_m - self.sim.home_alt_m)
        else:
            target_d = -_TAKEOFF_DEFAULT_M
        self._takeoff_target_d = min(target_d, -0.5)
        self.mode = Mode.TAKEOFF
        self.airborne = True
        return M.MAV_RESULT_ACCEPTED

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in DEFAULT_RATES_HZ and msg_id != M.MAVLINK_MSG_ID_ADSB_VEHICLE:
            return M.MAV_RESULT_UNSUPPORTED
        if msg_id == M.MAVLINK_MSG_ID_ADSB_VEHICLE:
            # Forwarded or not; intruder rates come from the scenario's report model.
            self.adsb_out = interval_us >= 0 if self.sim.autopilot == "ardupilot" else True
            return M.MAV_RESULT_ACCEPTED
        if interval_us == -1:
            self.rates_hz.pop(msg_id, None)
        elif interval_us == 0:
            self.rates_hz[msg_id] = DEFAULT_RATES_HZ[msg_id]
        elif interval_us > 0:
            self.rates_hz[msg_id] = min(1e6 / interval_us, 200.0)
        else:
            return M.MAV_RESULT_DENIED
        self._next_due[msg_id] = self.t_s
        return M.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, msg: MavMessage) -> None:
        """REQUEST_DATA_STREAM (ArduPilot only; PX4 ignores it): start (at req_message_rate
        Hz) or stop a stream group's messages; ALL includes the ADS-B traffic. No ack."""
        if self.sim.autopilot != "ardupilot" or not self._for_us(msg):
            return
        if msg.start_stop not in (0, 1):
            return
        rate = float(msg.req_message_rate) if msg.start_stop == 1 else 0.0
        sid = int(msg.req_stream_id)
        if sid == M.MAV_DATA_STREAM_ALL:
            members = tuple(m for group in _COPTER_STREAMS.values() for m in group)
            self.adsb_out = rate > 0
        else:
            members = _COPTER_STREAMS.get(sid, ())
        for mid in members:
            if rate > 0:
                self.rates_hz[mid] = rate
                self._next_due[mid] = self.t_s
            else:
                self.rates_hz.pop(mid, None)

    def _request_message(self, msg_id: int) -> int:
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send(self._autopilot_version())
        elif msg_id in DEFAULT_RATES_HZ:
            self._send(self._encode(msg_id))
        else:
            return M.MAV_RESULT_UNSUPPORTED
        return M.MAV_RESULT_ACCEPTED

    def _on_mission(self, msg: MavMessage) -> None:
        """The mission protocol's messages (sim_bridge.mission)."""
        if not self._for_us(msg):
            return
        kind, m = msg.get_type(), self.mission
        if kind == "MISSION_COUNT":
            m.on_count(msg, self.t_s)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            m.on_item(msg, self.t_s)
        elif kind == "MISSION_REQUEST_LIST":
            m.on_request_list(msg)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            m.on_request(msg)
        elif kind == "MISSION_CLEAR_ALL":
            m.on_clear_all(msg)
        elif kind == "MISSION_SET_CURRENT" and m.set_current(int(msg.seq)):
            self._mission_done = False
            self._send(self._encode(M.MAVLINK_MSG_ID_MISSION_CURRENT))
        if m.changed:  # a new (or no) mission: AUTO has nothing to fly from where it was
            m.changed = False
            self._mission_done = False
            if self.mode is Mode.MISSION:
                self._switch(Mode.HOLD)

    def _on_setpoint(self, msg: MavMessage) -> None:
        if not self._for_us(msg):
            return
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            self.counters.rejected["unsupported setpoint frame"] += 1
            return
        mask = msg.type_mask
        if not mask & _IGNORE_VEL:
            vec = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            kind = "velocity"
        elif not mask & _IGNORE_POS:
            vec = np.array([msg.x, msg.y, msg.z], dtype=float)
            kind = "position"
        else:
            self.counters.rejected["setpoint without position or velocity"] += 1
            return
        if not np.isfinite(vec).all():
            self.counters.rejected["non-finite setpoint"] += 1
            return
        self.setpoint = (kind, vec)
        self.setpoint_t_s = self.t_s
        self._guided_stopped = False
        self.counters.setpoints += 1

    # -- output -----------------------------------------------------------------------------
    def _send(self, msg: MavMessage, mav: Any = None) -> None:
        """Queue `msg` packed for `mav` (the vehicle's link by default): a hot message on an
        unsigned link by the companion's `fastcodec` (the bytes pymavlink packs)."""
        self._pending.append(pack(msg, mav or self.mav))

    def statustext(self, severity: int, text: str) -> None:
        self._log.info("STATUSTEXT %s", text)
        self._send(self.mav.statustext_encode(severity, text.encode()[:50]))

    def _boot_ms(self) -> int:
        return int(self.t_s * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self) -> MavMessage:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
        base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        if self.sim.autopilot == "ardupilot":
            autopilot, custom = M.MAV_AUTOPILOT_ARDUPILOTMEGA, int(_COPTER_SHOWN[self.mode])
        else:
            autopilot, custom = M.MAV_AUTOPILOT_PX4, self.mode.custom_mode
        return self.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, autopilot, base, custom, status)

    def _encode(self, msg_id: int) -> MavMessage:
        st = self.vehicle.state
        p, v = st.p_ned_m, st.v_ned_mps
        s = self.sim
        home_mm = int(round(s.home_alt_m * 1000))
        lat0, lon0 = int(round(s.home_lat_deg * 1e7)), int(round(s.home_lon_deg * 1e7))
        mav = self.mav
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(self._boot_ms(), *map(float, p), *map(float, v))
        if msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self.geodetic(p)
            hdg = (
                int(round(math.degrees(math.atan2(v[1], v[0])) % 360 * 100))
                if np.hypot(v[0], v[1]) > 0.1
                else 65535
            )
            return mav.global_position_int_encode(
                self._boot_ms(),
                int(round(lat * 1e7)),
                int(round(lon * 1e7)),
                int(round(alt * 1000)),
                int(round(-p[2] * 1000)),
                *(int(round(x * 100)) for x in v),
                hdg,
            )
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            yaw = math.atan2(v[1], v[0]) if np.hypot(v[0], v[1]) > 0.1 else 0.0
            return mav.attitude_encode(self._boot_ms(), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = M.MAV_LANDED_STATE_IN_AIR if self.airborne else M.MAV_LANDED_STATE_ON_GROUND
            if self.mode is Mode.TAKEOFF:
                landed = M.MAV_LANDED_STATE_TAKEOFF
            elif self.mode is Mode.LAND and self.airborne:
                landed = M.MAV_LANDED_STATE_LANDING
            return mav.extended_sys_state_encode(M.MAV_VTOL_STATE_MC, landed)
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = 0x0020_003F
            return mav.sys_status_encode(
                sensors, sensors, sensors, 100, 16000, -1, 90, 0, 0, 0, 0, 0, 0
            )
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            return mav.home_position_encode(
                lat0,
                lon0,
                home_mm,
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int(self.t_s * 1e6),
            )
        if msg_id == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            return mav.gps_global_origin_encode(lat0, lon0, home_mm, int(self.t_s * 1e6))
        if msg_id == M.MAVLINK_MSG_ID_UTM_GLOBAL_POSITION:  # its own, as PX4 sends it
            return self._utm_position(b"SIM-VEHICLE", self.t_s, p, v, 1.0, 0.2, 1.0)
        if msg_id == M.MAVLINK_MSG_ID_SYSTEM_TIME:  # the autopilot's GNSS time (UTC)
            return mav.system_time_encode(
                round((self.utc0_s + self.t_s) * 1e6), round(self.t_s * 1e3) & 0xFFFFFFFF
            )
        if msg_id == M.MAVLINK_MSG_ID_MISSION_CURRENT:
            n = len(self.mission.items)
            total = n - (self.sim.autopilot == "ardupilot") if n else 65535  # none: UINT16_MAX
            state = (
                M.MISSION_STATE_NO_MISSION if n == 0
                else M.MISSION_STATE_COMPLETE if self._mission_done
                else M.MISSION_STATE_ACTIVE if self.mode is Mode.MISSION
                else M.MISSION_STATE_NOT_STARTED
            )  # fmt: skip
            return mav.mission_current_encode(
                min(self.mission.current, 0xFFFF), total, state, int(self.mode is Mode.MISSION)
            )
        if msg_id == M.MAVLINK_MSG_ID_ALTITUDE:
            amsl = s.home_alt_m - float(p[2])
            return mav.altitude_encode(
                int(self.t_s * 1e6),
                amsl,
                amsl,
                -float(p[2]),
                -float(p[2]),
                -float(p[2]),
                -float(p[2]),
            )
        raise ValueError(f"no encoder for message id {msg_id}")  # pragma: no cover

    def _autopilot_version(self) -> MavMessage:
        caps = (
            M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        )
        return self.mav.autopilot_version_encode(
            caps, (1 << 24) | (15 << 16), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5349_4D42
        )

    def _adsb(self, nb: _Neighbor, t_s: float) -> None:
        """Send what the neighbor's sources have due at t_s (most steps: nothing)."""
        if t_s + 1e-12 < nb.next_event_s:
            return
        next_s = math.inf
        for announce, gen in nb.sources:
            if announce == "remote_id":
                if t_s >= nb.next_basic_id_s:
                    nb.next_basic_id_s = t_s + 1.0
                    self._send(self._basic_id(nb))
                next_s = min(next_s, nb.next_basic_id_s)
            for rep in gen.poll(t_s, nb.motion.p_ned_m, nb.motion.v_ned_mps):
                self._announce(nb, announce, gen, rep, t_s)
            next_s = min(next_s, gen.next_event_s)
        nb.next_event_s = next_s

    def _announce(
        self, nb: _Neighbor, announce: str, gen: ReportGenerator, rep: NeighborReport, t_s: float
    ) -> None:
        """Send one report of a neighbor as its source `announce` would."""
        if announce == "utm":
            self._send(self._utm(nb, gen, rep), self._utm_relay)
            self.counters.utm_sent += 1
            return
        lat, lon, alt = self.geodetic(rep.p_ned_m)
        if announce == "remote_id":
            self._send(self._remote_id(nb, gen, rep, lat, lon, alt))
            self.counters.remote_id_sent += 1
            return
        if announce == "mavlink":
            v = rep.v_ned_mps if rep.v_ned_mps is not None else np.zeros(3)
            msg = nb.mav.global_position_int_encode(
                int(round(rep.t_s * 1000)) & 0xFFFFFFFF,
                int(round(lat * 1e7)),
                int(round(lon * 1e7)),
                int(round(alt * 1000)),
                int(round(-rep.p_ned_m[2] * 1000)),
                *(int(round(x * 100)) for x in v),
                65535,
            )
            self._send(msg, nb.mav)
            return
        if not self.adsb_out:
            return  # ArduCopter before its ADSB rate is set: the traffic is not sent
        tslc = int(min(max(t_s - rep.t_s, 0.0), 255.0))
        flags = (
            M.ADSB_FLAGS_VALID_COORDS
            | M.ADSB_FLAGS_VALID_ALTITUDE
            | M.ADSB_FLAGS_SIMULATED
            | (M.ADSB_FLAGS_VALID_CALLSIGN if nb.spec.callsign else 0)
        )
        heading = hor = ver = 0
        if rep.v_ned_mps is not None:
            heading, hor, ver = _course(rep.v_ned_mps)
            hor = min(hor, 65535)
            flags |= M.ADSB_FLAGS_VALID_HEADING | M.ADSB_FLAGS_VALID_VELOCITY
            flags |= M.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
        alt_type = (
            M.ADSB_ALTITUDE_TYPE_GEOMETRIC
            if gen.model.altitude_type == "geometric"
            else M.ADSB_ALTITUDE_TYPE_PRESSURE_QNH
        )
        if alt_type == M.ADSB_ALTITUDE_TYPE_PRESSURE_QNH:
            flags |= M.ADSB_FLAGS_BARO_VALID
        msg = self.mav.adsb_vehicle_encode(
            nb.spec.icao,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            alt_type,
            int(round(alt * 1000)),
            heading,
            hor,
            ver,
            nb.spec.callsign.encode()[:9].ljust(9, b"\0"),
            nb.spec.emitter_type,
            tslc,
            flags,
            1200,
        )
        self._send(msg)
        self.counters.adsb_sent += 1

    def _remote_id(
        self,
        nb: _Neighbor,
        gen: ReportGenerator,
        rep: NeighborReport,
        lat: float,
        lon: float,
        alt_amsl: float,
    ) -> Any:
        """OPEN_DRONE_ID_LOCATION as a Remote ID receiver forwards it: the stated accuracies
        are the smallest enum bounds that cover the report model's 95 % radii; the time
        stamp is the measurement's, in seconds after the UTC hour (0.1 s)."""
        acc, vacc = gen.accuracy_m, gen.velocity_accuracy_mps
        hor, ver = _enum_covering(ODID_HOR_ACC_M, acc), _enum_covering(ODID_VER_ACC_M, acc)
        spd = _enum_covering(ODID_SPEED_ACC_MPS, vacc)
        direction, speed, climb = 36100, 25500, 6300  # "unknown"
        if rep.v_ned_mps is not None:
            direction, speed, climb = _course(rep.v_ned_mps)
            speed, climb = min(speed, 25425), max(-6200, min(6200, climb))
        geometric = gen.model.altitude_type == "geometric"
        return self.mav.open_drone_id_location_encode(
            0,
            0,
            _padded(nb.spec.id.encode(), 20),
            M.MAV_ODID_STATUS_AIRBORNE,
            direction,
            speed,
            climb,
            round(lat * 1e7),
            round(lon * 1e7),
            alt_amsl if not geometric else -1000.0,
            alt_amsl + self.sim.geoid_height_m if geometric else -1000.0,
            M.MAV_ODID_HEIGHT_REF_OVER_TAKEOFF,
            -1000.0,
            hor,
            ver if geometric else 0,
            0 if geometric else ver,
            spd,
            math.floor((self.utc0_s + rep.t_s) % 3600.0 * 10.0) / 10.0,  # cut to tenths
            1,  # MAV_ODID_TIME_ACC_0_1_SECOND
        )

    def _basic_id(self, nb: _Neighbor) -> Any:
        """OPEN_DRONE_ID_BASIC_ID as a receiver forwards it: UAS ID = the intruder's id, a
        serial number, a multirotor."""
        return self.mav.open_drone_id_basic_id_encode(
            0,
            0,
            _padded(nb.spec.id.encode(), 20),
            M.MAV_ODID_ID_TYPE_SERIAL_NUMBER,
            M.MAV_ODID_UA_TYPE_HELICOPTER_OR_MULTIROTOR,
            _padded(nb.spec.id.encode(), 20),
        )

    def _utm(self, nb: _Neighbor, gen: ReportGenerator, rep: NeighborReport) -> Any:
        """UTM_GLOBAL_POSITION as a UTM service relays a neighbor's: the report model's
        noise as its 1-σ accuracies."""
        sigma_m = gen.accuracy_m / SIGMAS_PER_ACCURACY
        vel_sigma_mps = gen.velocity_accuracy_mps / SIGMAS_PER_ACCURACY
        return self._utm_position(
            nb.spec.id.encode(), rep.t_s, rep.p_ned_m, rep.v_ned_mps, sigma_m, vel_sigma_mps,
            gen.model.rate_hz,
        )  # fmt: skip

    def _utm_position(
        self,
        uas_id: bytes,
        t_s: float,
        p_ned_m: Arr,
        v_ned_mps: Arr | None,
        sigma_m: float,
        vel_sigma_mps: float,
        rate_hz: float,
    ) -> Any:
        """UTM_GLOBAL_POSITION of a position measured at simulator time t_s: UTC time (µs),
        the ellipsoidal height, 1-σ accuracies, airborne, no intent."""
        flags = (
            M.UTM_DATA_AVAIL_FLAGS_TIME_VALID
            | M.UTM_DATA_AVAIL_FLAGS_UAS_ID_AVAILABLE
            | M.UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE
            | M.UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE
            | M.UTM_DATA_AVAIL_FLAGS_RELATIVE_ALTITUDE_AVAILABLE
        )
        v = np.zeros(3)
        if v_ned_mps is not None:
            v = v_ned_mps
            flags |= M.UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE
            flags |= M.UTM_DATA_AVAIL_FLAGS_VERTICAL_VELO_AVAILABLE
        lat, lon, alt_amsl = self.geodetic(p_ned_m)
        sigma_mm = min(round(sigma_m * 1000), 65535)
        return self.mav.utm_global_position_encode(
            round((self.utc0_s + t_s) * 1e6),
            _padded(uas_id, 18),
            round(lat * 1e7),
            round(lon * 1e7),
            round((alt_amsl + self.sim.geoid_height_m) * 1000),
            round(-float(p_ned_m[2]) * 1000),
            *(max(-32767, min(32767, round(float(x) * 100))) for x in v),
            sigma_mm,
            sigma_mm,
            min(round(vel_sigma_mps * 100), 65535),
            0,
            0,
            0,
            min(round(100.0 / rate_hz), 65535),
            M.UTM_FLIGHT_STATE_AIRBORNE,
            flags,
        )

    # -- dynamics ---------------------------------------------------------------------------
    def _command(self) -> Arr:
        st = self.vehicle.state
        if not self.armed or not self.airborne:
            return np.zeros(3)
        if self.mode is Mode.OFFBOARD and self.setpoint is not None and not self._guided_stopped:
            kind, vec = self.setpoint
            if kind == "velocity":
                return vec
            return clip_setpoint(1.0 * (vec - st.p_ned_m), self.limits)
        if self.mode is Mode.TAKEOFF:
            err_d = self._takeoff_target_d - st.p_ned_m[2]
            if abs(err_d) < 0.1:
                self._switch(Mode.HOLD)
            return np.array([0.0, 0.0, float(np.clip(err_d, -_CLIMB_MPS, _CLIMB_MPS))])
        if self.mode is Mode.LAND:
            return np.array([0.0, 0.0, _LAND_MPS])
        if self.mode is Mode.MISSION and not self._mission_done:
            return self._mission_command()
        return clip_setpoint(1.0 * (self.hold_ned_m - st.p_ned_m), self.limits)

    def _mission_command(self) -> Arr:
        """Towards the current item at `[sim] mission_speed_mps`, slowing near it; an item is
        reached within its acceptance radius (param2, else `mission_accept_radius_m`), and
        items without a position are passed over. After the last, PX4 holds (AUTO.LOITER);
        ArduCopter holds where it is, still in AUTO."""
        m, p = self.mission, self.vehicle.state.p_ned_m
        while m.current < len(m.items):
            item = m.items[m.current]
            if item.command not in (NAV_WAYPOINT, NAV_TAKEOFF):
                m.current += 1
                continue
            target = target_ned_m(
                item, lambda *g: np.array(self._frame.to_ned(*g)), self.sim.home_alt_m
            )
            if item.command == NAV_TAKEOFF:
                target[:2] = p[:2]  # straight up
            err = target - p
            dist = float(np.linalg.norm(err))
            radius = item.param2 if item.command == NAV_WAYPOINT and item.param2 > 0 else None
            if dist <= (radius or self.sim.mission_accept_radius_m):
                self._send(self.mav.mission_item_reached_encode(item.seq))
                m.current += 1
                self._send(self._encode(M.MAVLINK_MSG_ID_MISSION_CURRENT))
                continue
            speed = min(self.sim.mission_speed_mps, max(0.5, 0.8 * dist))
            return clip_setpoint(err / dist * speed, self.limits)
        self._mission_done = True
        m.current = max(len(m.items) - 1, 0)
        self.hold_ned_m = p.copy()
        self.statustext(M.MAV_SEVERITY_INFO, "Mission finished")
        self._send(self._encode(M.MAVLINK_MSG_ID_MISSION_CURRENT))
        if self.sim.autopilot == "px4":
            self._switch(Mode.HOLD)
        return clip_setpoint(1.0 * (self.hold_ned_m - p), self.limits)

    def _physics(self, dt: float) -> None:
        stale_s = self.t_s - self.setpoint_t_s
        if self.sim.autopilot == "ardupilot":
            if (
                self.mode is Mode.OFFBOARD
                and not self._guided_stopped
                and (self.setpoint is None or stale_s > self.sim.guided_timeout_s)
            ):
                # GUIDED without a fresh target: stop and hold here, stay in GUIDED
                self._guided_stopped = True
                self.hold_ned_m = self.vehicle.state.p_ned_m.copy()
                self.counters.offboard_losses += self.setpoint is not None
        elif self.mode is Mode.OFFBOARD and stale_s > self.sim.offboard_loss_timeout_s:
            self.counters.offboard_losses += 1
            self._switch(Mode.HOLD)
            self.statustext(
                M.MAV_SEVERITY_CRITICAL, "Failsafe: offboard setpoints lost, switching to Hold"
            )
        if not self.airborne:
            self.vehicle.state.v_ned_mps[:] = 0.0
            if (
                self._landed_since_s is not None
                and self.armed
                and self.t_s - self._landed_since_s > 2.0
            ):
                self.armed = False
                self._landed_since_s = None
                self.statustext(M.MAV_SEVERITY_INFO, "Landing detected, disarmed")
            return
        disturbance = None
        if self.sim.gust_accel_mps2 > 0:
            decay = math.exp(-dt / 2.0)
            self._gust = decay * self._gust + self._rng.normal(
                0, self.sim.gust_accel_mps2, 3
            ) * math.sqrt(1 - decay**2)
            disturbance = self._gust
        if self._wind is not None:
            # Steady wind the velocity loop has not fully rejected: a drag-like pull.
            drag = 0.05 * (self._wind - self.vehicle.state.v_ned_mps)
            disturbance = drag if disturbance is None else disturbance + drag
        self.vehicle.step(self._command(), dt, disturbance)
        st = self.vehicle.state
        if st.p_ned_m[2] >= 0.0 and st.v_ned_mps[2] >= 0.0 and self.mode is not Mode.TAKEOFF:
            st.p_ned_m[2] = 0.0
            st.v_ned_mps[:] = 0.0
            self.airborne = False
            self._landed_since_s = self.t_s if self.mode is Mode.LAND else None
        else:
            self._landed_since_s = None

    def step(self, dt_s: float) -> list[bytes]:
        """Advance the world by dt_s (sub-stepped at physics_dt_s); return packets to send."""
        n_sub = max(1, math.ceil(dt_s / self.sim.physics_dt_s - 1e-9))
        h = dt_s / n_sub
        for _ in range(n_sub):
            self._physics(h)
            for nb in self.neighbors:
                nb.motion.step(h)
            self.t_s += h
            for nb in self.neighbors:
                self._adsb(nb, self.t_s)
            if self.truth is not None:
                self.truth.write(self.t_s, self._truth_rows())
        self.mission.poll(self.t_s)
        for msg_id, rate in self.rates_hz.items():
            if self.t_s + 1e-9 >= self._next_due.get(msg_id, 0.0):
                self._send(self._encode(msg_id))
                self._next_due[msg_id] = max(self._next_due.get(msg_id, 0.0) + 1.0 / rate, self.t_s)
        out, self._pending = self._pending, []
        return out

    def close(self) -> None:
        if self.truth is not None:
            self.truth.close()


_HANDLERS: dict[str, Callable[[SimBridge, MavMessage], None]] = {
    "SET_MODE": SimBridge._on_set_mode,
    "COMMAND_LONG": SimBridge._on_command,
    "COMMAND_INT": SimBridge._on_command,
    "SET_POSITION_TARGET_LOCAL_NED": SimBridge._on_setpoint,
    "REQUEST_DATA_STREAM": SimBridge._on_request_data_stream,
    **{
        kind: SimBridge._on_mission
        for kind in (
            "MISSION_COUNT",
            "MISSION_ITEM_INT",
            "MISSION_ITEM",
            "MISSION_REQUEST_LIST",
            "MISSION_REQUEST_INT",
            "MISSION_REQUEST",
            "MISSION_CLEAR_ALL",
            "MISSION_SET_CURRENT",
        )
    },
}
