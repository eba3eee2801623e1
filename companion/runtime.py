"""The companion's control logic, synchronous and deterministic (docs/design.md §2, 5).

`CompanionCore` takes received bytes (`handle_vehicle`, `handle_upstream`) and is ticked
at a fixed rate (`tick`); it returns the bytes to send and the tick's flight record. The
asyncio daemon drives it from sockets and a monotonic clock; the lockstep harness drives it
from `sim_bridge` on a simulated clock. No I/O happens here.

Offboard discipline: a setpoint is produced only by a tick whose inputs are fresh (own state
younger than `own_state_timeout_s`, NED origin known, vehicle armed and not landed, and in
filter mode an upstream setpoint younger than `upstream_timeout_s`). Otherwise the tick
sends nothing, and nothing re-sends old setpoints: PX4's offboard-loss failsafe
(COM_OF_LOSS_T) switches to Hold, ArduCopter's GUIDED velocity timeout (GUID_TIMEOUT, 3 s)
stops the vehicle. Both are told apart by HEARTBEAT.autopilot (`VehicleStatus`): OFFBOARD
is requested from PX4, GUIDED from ArduPilot; HOLD or LOITER on exit.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import CompanionConfig
from companion.core import tracks
from companion.core.cpa import CpaSwitch, closest_approach, closest_approach_floats
from companion.core.filter import FLOATS_MAX_N, Action, Avoidance, FilterResult, SafetyFilter
from companion.core.nominal import goal_velocity
from companion.core.observer import EstimatorBank, IngestResult
from companion.core.report import NeighborReport
from companion.core.vehicle import predict_state
from companion.fleet.feed import FleetReport
from companion.link import px4
from companion.link.ardupilot import COPTER_TYPES, MESSAGE_RATES_HZ, STREAMS_HZ, CopterMode
from companion.link.codec import (
    SEVERITY_CRITICAL,
    SEVERITY_INFO,
    SEVERITY_NOTICE,
    SEVERITY_WARNING,
    THREAT_HIGH,
    THREAT_LOW,
    THREAT_NONE,
    CommandAck,
    Decoder,
    Encoder,
    Identity,
    LandedState,
    MissionCount,
    MissionCurrent,
    MissionItem,
    OwnState,
    UpstreamSetpoint,
    VehicleStatus,
    signing_state,
)
from companion.link.mission import MissionReader
from companion.logs.record import EventKind, NeighborRecord, TickEvent, TickRecord
from companion.placement import Origin, Placement

Arr = NDArray[np.float64]

_STREAM_BEFORE_OFFBOARD_S = 1.0
_OFFBOARD_RETRY_S = 2.0
_COLLISION_PERIOD_S = 1.0
_ORIGIN_REQUEST_S = 5.0  # while there is no NED origin, ask for one this often
_TAKEOVER_RETRY_S = 0.2  # shield: ask for OFFBOARD / GUIDED again this often until it follows
_HAND_BACK_RETRY_S = 1.0  # ... and for the mode handed back, until a HEARTBEAT shows it
_HAND_BACK_TRIES = 5
_DO_SET_MODE = 176  # MAV_CMD_DO_SET_MODE
_EPISODE_END_S = 2.0  # an avoidance or fallback episode ends after this long clear


@dataclass
class TickOutput:
    """What one tick sends and records (`companion.logs.record.TickRecord`)."""

    packets: list[bytes]
    record: TickRecord


@dataclass
class Threat:
    id: str
    level: int
    h: float
    t_cpa_s: float
    d_cpa_hor_m: float
    d_cpa_alt_m: float
    range_m: float  # horizontal, from us to its estimate
    bearing_deg: float  # clockwise from north, 0-360

    @property
    def name(self) -> str:
        """The aircraft as an operator reads it: the track id without its kind (an ICAO
        address, a system id, a UAS ID, a fleet member's name)."""
        return tracks.parse(self.id)[1]

    def detail(self) -> str:
        cpa = (
            f", CPA {self.d_cpa_hor_m:.0f} m in {self.t_cpa_s:.0f} s"
            if math.isfinite(self.d_cpa_hor_m) and math.isfinite(self.t_cpa_s)
            else ""
        )
        return f"{self.id} at {self.range_m:.0f} m, bearing {self.bearing_deg:.0f}°{cpa}"


@dataclass
class _Episode:
    """An avoidance (or fallback) episode: from its first intervening tick until it has been
    clear for `_EPISODE_END_S`, so that reports arriving one by one do not flap it."""

    threat: Threat | None
    name: str = ""  # the aircraft as the operator reads it
    clear_since_s: float | None = None
    deviation_mps: float = 0.0

    def over(self, active: bool, t_s: float) -> bool:
        """This tick's part: still on while `active`; over once clear for `_EPISODE_END_S`."""
        if active:
            self.clear_since_s = None
            return False
        self.clear_since_s = t_s if self.clear_since_s is None else self.clear_since_s
        return t_s - self.clear_since_s >= _EPISODE_END_S


def mode_name(st: VehicleStatus) -> str:
    """The vehicle's mode as its autopilot names it (PX4's, ArduCopter's)."""
    if st.ardupilot:
        try:
            return CopterMode(st.custom_mode).name
        except ValueError:
            return f"mode {st.custom_mode}"
    mode = px4.Mode.decode(st.custom_mode)
    return mode.name if mode is not None else f"custom mode {st.custom_mode:#x}"


def _avoidance_text(mode: str, threat: Threat | None, name: str, end: bool = False) -> str:
    """The STATUSTEXT at the start (or end) of an avoidance episode: the aircraft (`name`),
    its range and bearing, how close it would come (≤ 50 characters, MAVLink's limit)."""
    if end:
        head = "Avoidance clear"
    else:
        head = "Avoidance would act" if mode == "monitor" else "Avoidance active"
    if threat is None:
        return head
    where = f"{name} {threat.range_m:.0f} m brg {threat.bearing_deg:03.0f}"
    cpa = f", CPA {threat.d_cpa_hor_m:.0f} m" if math.isfinite(threat.d_cpa_hor_m) else ""
    return f"{head}: {where}{'' if end else cpa}"[:50]


@dataclass
class _Takeover:
    """Shield mode's takeover: from which mode, when, and since when it has been clear."""

    t_s: float
    from_custom_mode: int
    from_name: str
    v_ned_mps: Arr  # the vehicle's velocity at the takeover: the nominal without a mission
    followed_s: float | None = None
    seen_offboard: bool = False  # a HEARTBEAT showed OFFBOARD / GUIDED
    clear_since_s: float | None = None
    asked_s: float = -math.inf


@dataclass
class _Notices:
    """Rate-limited STATUSTEXT: at most one per interval; the newest pending text wins."""

    interval_s: float
    last_t_s: float = -math.inf
    pending: list[tuple[int, str]] = field(default_factory=list)

    def push(self, severity: int, text: str) -> None:
        self.pending = [p for p in self.pending if p[1] != text] + [(severity, text)]

    def due(self, t_s: float) -> tuple[int, str] | None:
        if not self.pending or t_s - self.last_t_s < self.interval_s:
            return None
        self.last_t_s = t_s
        crit = [p for p in self.pending if p[0] <= SEVERITY_CRITICAL]
        item = crit[0] if crit else self.pending[-1]
        self.pending.remove(item)
        return item


class CompanionCore:
    """State and decisions of one companion; see the module docstring for the contract."""

    def __init__(
        self,
        cfg: CompanionConfig,
        logger: logging.Logger | None = None,
        signing_key: bytes | None = None,
        signing_timestamp: int = 0,
    ) -> None:
        """`signing_key`: MAVLink 2 signing on both links (the key file's content, read by
        the caller), starting at `signing_timestamp` (see `companion.link.signing`)."""
        self.cfg = cfg
        self._log = logger or logging.getLogger(__name__)
        link = cfg.link

        def state() -> Any:
            if signing_key is None:
                return None
            return signing_state(signing_key, link.signing_link_id, signing_timestamp)

        sign, up_sign = state(), state()  # one per link: each keeps its streams' timestamps
        self.signing = sign  # shared by the vehicle link's decoder and encoder
        # The vehicle's local frame, own position and UTC clock, for every source: the vehicle
        # link states them; the upstream link (the ground station) places with its own.
        self.placement = Placement(cfg.traffic)
        self.decoder = Decoder(link, cfg.traffic, signing=sign, placement=self.placement)
        self.upstream_decoder = Decoder(link, cfg.traffic, upstream=True, signing=up_sign)
        self.encoder = Encoder(link, sign)
        self.bank = EstimatorBank(
            cfg.estimator, cfg.barrier.velocity_error_mps, cfg.barrier.neighbor_accel_max_mps2
        )
        d = cfg.daemon
        self.filter: Avoidance = (
            CpaSwitch(
                cfg.filter, d.cpa_horizon_s, d.cpa_distance_factor, d.cpa_recover_s, 1 / d.tick_hz
            )
            if d.avoidance == "cpa_switch"
            else SafetyFilter(cfg.filter, logger=self._log)
        )
        self.own: OwnState | None = None
        self.status: VehicleStatus | None = None
        self.landed: bool | None = None
        self.origin: Origin | None = None
        self.upstream: UpstreamSetpoint | None = None
        self.commanding = False
        self.stream_since_s: float | None = None
        self.offboard_requested_s = -math.inf
        self.we_requested_offboard = False
        # The vehicle followed us (OFFBOARD / GUIDED) and then left that mode while we were
        # commanding: the pilot (or the autopilot's failsafe) decided. Set: we stand back.
        self.followed = False
        self.pilot_override = ""
        self._avoiding: _Episode | None = None
        self._fallback: _Episode | None = None
        self.not_ready_reason = "starting"
        self.notices = _Notices(cfg.daemon.statustext_interval_s)
        self.last_collision_s = -math.inf
        self.ticks = 0
        self.setpoints_sent = 0
        # The setpoints sent lately (tick time, s; setpoint, m/s): what the vehicle has flown
        # since its last state was measured (`_own_now`; those of this stream only).
        self._sent: deque[tuple[float, Arr]] = deque(
            maxlen=math.ceil(d.own_state_timeout_s * d.tick_hz) + 2
        )
        self.reports_used = 0
        self.rejected_fleet: Counter[str] = Counter()
        self._events: list[TickEvent] = []
        self._asked = False  # the ArduPilot streams were requested
        self._origin_asked_s = -math.inf
        # Shield mode: the vehicle's mission as read from it, and the takeover under way.
        self.mission = MissionReader() if d.mode == "shield" else None
        self.takeover: _Takeover | None = None
        self._handing_back: tuple[int, float, int] | None = None  # (mode, asked at, times)
        self._yielded = False  # the pilot ended a takeover: none again until this episode ends
        self.takeover_delays_s: list[float] = []
        self._outbox: list[bytes] = []  # answers to the mission protocol, sent with the tick
        self._last_tracks: tuple[list[str], Any] = ([], None)

    # -- input ------------------------------------------------------------------------------
    def handle_vehicle(self, data: bytes, t_rx_s: float) -> bool:
        """Use received bytes; True if they held an accepted frame from the vehicle."""
        for ev in self.decoder.decode(data, t_rx_s):
            if isinstance(ev, OwnState):
                self.own = ev
            elif isinstance(ev, NeighborReport):
                self._use(ev, t_rx_s)
            elif isinstance(ev, Identity):
                self.bank.declare_identity(ev.track_id, ev.uas_id)
            elif isinstance(ev, VehicleStatus):
                self._watch_mode(ev)
                self.status = ev
            elif isinstance(ev, LandedState):
                self.landed = ev.landed
            elif isinstance(ev, Origin):
                self.origin = ev
            elif isinstance(ev, CommandAck):
                if ev.result != 0:
                    self._log.warning(
                        "vehicle refused command %d (result %d)", ev.command, ev.result
                    )
                elif ev.command == _DO_SET_MODE and ev.to_us and self.takeover is not None:
                    self._followed(t_rx_s)
            elif self.mission is not None:
                self._mission_event(ev, t_rx_s)
        return self.decoder.from_peer

    def _mission_event(self, ev: object, t_rx_s: float) -> None:
        """The mission download's protocol (shield mode): answer at once, in the next tick."""
        assert self.mission is not None
        answer: str | int | None = None
        if isinstance(ev, MissionCurrent):
            self.mission.on_current(ev)
        elif isinstance(ev, MissionCount):
            answer = self.mission.on_count(ev, t_rx_s)
        elif isinstance(ev, MissionItem):
            answer = self.mission.on_item(ev, t_rx_s)
        self._outbox += self._mission_packets(answer)

    def _mission_packets(self, what: str | int | None) -> list[bytes]:
        enc = self.encoder
        if what is None:
            return []
        if what == "ack":
            self._log.info("mission read: %d items", self.mission.count if self.mission else 0)
            return [enc.mission_ack()]
        return [
            enc.mission_request_list() if what == "list" else enc.mission_request_item(int(what))
        ]

    def handle_fleet(self, rep: FleetReport, t_rx_s: float, age_s: float) -> None:
        """Use a fleet report (MQTT) received at `t_rx_s`, measured `age_s` before."""
        p = self.placement.locate(rep.lat_deg, rep.lon_deg, rep.alt_m)
        if isinstance(p, str):
            self.rejected_fleet[p] += 1
            return
        v = None if rep.v_ned_mps is None else np.asarray(rep.v_ned_mps, dtype=float)
        acc = self.cfg.mqtt.fleet_accuracy_m if rep.accuracy_m is None else rep.accuracy_m
        nr = NeighborReport(
            tracks.fleet(rep.sender), t_rx_s - age_s, p, v, acc, "mqtt",
            speed_max_mps=self.cfg.traffic.speed_max("mqtt"),
        )  # fmt: skip
        res = self._use(nr, t_rx_s)
        if not res.accepted:
            self.rejected_fleet[res.reason] += 1

    def _use(self, rep: NeighborReport, t_rx_s: float) -> IngestResult:
        """Hand a report to the estimator; say so when it shows its source's speed bound wrong."""
        too_fast = self.bank.too_fast
        res = self.bank.ingest(rep, t_rx_s)
        if res.accepted:
            self.reports_used += 1
        if self.bank.too_fast > too_fast:
            self._log.warning(
                "%s flies faster than the %.0f m/s its source (%s) states: its track no longer "
                "uses that speed bound",
                rep.id, rep.speed_max_mps or math.nan, rep.source,
            )  # fmt: skip
        return res

    def set_stream_links(self, vehicle: bool, upstream: bool) -> None:
        """Which links are byte streams (serial), where a frame may span two reads; on a
        datagram link a frame cut at the end of a read is refused (`Decoder.decode`)."""
        self.decoder.stream = vehicle
        self.upstream_decoder.stream = upstream

    def set_utc_offset(self, offset_s: float) -> None:
        """UTC (UNIX seconds) = the companion clock + `offset_s`: what turns Remote ID's time
        stamps (seconds after the UTC hour) into ages."""
        self.placement.utc_offset_s = offset_s

    def own_geodetic(self) -> tuple[float, float, float, Arr, float] | None:
        """(lat_deg, lon_deg, alt_m, v_ned_mps, t_s) of the newest own state, if located."""
        if self.own is None or self.placement.frame is None:
            return None
        lat, lon, alt = self.placement.frame.to_geodetic(self.own.p_ned_m)
        return lat, lon, alt, self.own.v_ned_mps, self.own.t_s

    def _event(self, kind: EventKind, detail: str = "") -> None:
        self._events.append({"kind": kind, "detail": detail})

    def handle_upstream(self, data: bytes, t_rx_s: float) -> bool:
        """Use received upstream bytes; True if they held a frame from `upstream_sysid`."""
        for ev in self.upstream_decoder.decode(data, t_rx_s):
            if isinstance(ev, UpstreamSetpoint):
                self.upstream = ev
        return self.upstream_decoder.from_peer

    def housekeeping(self, t_s: float) -> list[bytes]:
        """What the companion sends at the heartbeat rate: its HEARTBEAT, and the requests
        that get the vehicle's data flowing — the NED origin (MAV_CMD_REQUEST_MESSAGE for
        GPS_GLOBAL_ORIGIN and HOME_POSITION) every 5 s while there is none, and on ArduPilot, which
        streams nothing until asked, its streams (`companion.link.ardupilot.STREAMS_HZ`,
        `MESSAGE_RATES_HZ`) once the autopilot is known and again whenever the own state
        has stopped (a rebooted autopilot forgets them)."""
        enc = self.encoder
        out = [enc.heartbeat()]
        if self.placement.frame is None and t_s - self._origin_asked_s >= _ORIGIN_REQUEST_S:
            out += enc.request_origin()
            self._origin_asked_s = t_s
        hb = self._handing_back
        if hb is not None and self.status is not None and t_s - hb[1] >= _HAND_BACK_RETRY_S:
            if hb[2] >= _HAND_BACK_TRIES:
                self._log.warning("the vehicle did not return to its mission when asked")
                self._handing_back = None
            else:
                out.append(self.encoder.set_mode(*self.status.request_for(hb[0])))
                self._handing_back = (hb[0], t_s, hb[2] + 1)
        own_stale = self.own is None or t_s - self.own.t_s > self.cfg.daemon.own_state_timeout_s
        if self.status is not None and self.status.ardupilot and (own_stale or not self._asked):
            out += [enc.data_stream(s, hz) for s, hz in STREAMS_HZ]
            out += [enc.message_interval(m, hz) for m, hz in MESSAGE_RATES_HZ]
            self._asked = True
        return out

    def counters(self) -> dict[str, Any]:
        """What was received, used and refused, by reason (for logs and status)."""
        return {
            "ticks": self.ticks,
            "setpoints_sent": self.setpoints_sent,
            "reports_used": self.reports_used,
            "rejected_mavlink": dict(self.decoder.rejected),
            "rejected_upstream": dict(self.upstream_decoder.rejected),
            "rejected_reports": dict(self.bank.rejected),
            "speed_bound_exceeded": self.bank.too_fast,
            "association": dict(self.bank.assoc.counts),
            "rejected_fleet": dict(self.rejected_fleet),
            "received": dict(self.decoder.received),
        }

    def last_tracks(self) -> tuple[list[str], list[float]]:
        """The tracks of the last tick and their horizontal ranges, m (for the operator's
        log, at 1 Hz)."""
        ids, est = self._last_tracks
        if not ids or self.own is None:
            return list(ids), [math.nan] * len(ids)
        d = np.asarray(est.p_ned_m)[:, :2] - self.own.p_ned_m[:2]
        return list(ids), np.hypot(d[:, 0], d[:, 1]).tolist()

    # -- decisions --------------------------------------------------------------------------
    def _watch_mode(self, st: VehicleStatus) -> None:
        """A mode change away from ours, after the vehicle followed us, wins at once: no
        setpoint and no mode request until the vehicle is put back in OFFBOARD / GUIDED (in
        shield mode: or back in its mission). During a takeover, a mode other than ours and,
        before the vehicle was seen in ours, the one taken over from is the pilot's too
        (while commanding: a failsafe's Hold during lost inputs is no override)."""
        tk = self.takeover
        if tk is not None and st.offboard:
            self._followed(st.t_s)
            tk.seen_offboard = True
        elif tk is not None and self.commanding:
            if tk.seen_offboard or st.custom_mode != tk.from_custom_mode:
                reason = f"pilot took over ({mode_name(st)})"
                self._drop_takeover(reason)
                self._yielded = True  # this encounter is the pilot's: no new takeover in it
                if not st.mission:  # back in its mission, shield watches again at once
                    self.pilot_override = reason
                return
        elif tk is not None:  # not commanding (inputs lost): asked again once ready
            tk.followed_s, tk.seen_offboard, tk.asked_s = None, False, -math.inf
        if self._handing_back is not None and st.custom_mode == self._handing_back[0]:
            self._handing_back = None
        if st.offboard or (self.mission is not None and st.mission):
            self.followed = self.followed or (self.commanding and st.offboard)
            self.pilot_override = ""
        elif self.followed and self.commanding and not self.pilot_override:
            self.pilot_override = f"pilot took over ({mode_name(st)})"
            self.followed = False

    def _readiness(self, t_s: float) -> str:
        d = self.cfg.daemon
        if self.pilot_override:
            return self.pilot_override
        if self.own is None:
            return "no own state"
        if t_s - self.own.t_s > d.own_state_timeout_s:
            return "own state lost"
        if self.placement.frame is None:
            return "no NED origin"
        if self.status is None or not self.status.armed:
            return "disarmed"
        if self.status.ardupilot and self.status.vehicle_type not in COPTER_TYPES:
            return f"ArduPilot vehicle type {self.status.vehicle_type}: only Copter's modes known"
        if self.landed:
            return "landed"
        if d.mode == "filter":
            if self.upstream is None:
                return "no upstream setpoints"
            if t_s - self.upstream.t_s > d.upstream_timeout_s:
                return "upstream setpoints stale"
        return ""

    def _threats(
        self, ids: list[str], res: FilterResult, p: Arr, v: Arr, est_p: Arr, est_v: Arr
    ) -> Threat | None:
        """The most urgent neighbor (highest threat level, then lowest h; in plain floats for
        up to four, vectorised for more). Level high: its barrier is at or past its boundary
        or its row binds; low: a CPA conflict (`closest_approach`, the `[daemon] cpa_*` box
        and horizon)."""
        valid = np.flatnonzero(res.valid)
        if valid.size == 0:
            return None
        if valid.size == est_p.shape[0]:
            d, w, h, act = est_p - p, est_v - v, res.h, res.active
        else:
            d, w, h, act = est_p[valid] - p, est_v[valid] - v, res.h[valid], res.active[valid]
        b, dm = self.cfg.barrier, self.cfg.daemon
        f = dm.cpa_distance_factor
        box = (dm.cpa_horizon_s, f * b.r_h_m, f * b.r_v_m)
        if valid.size <= FLOATS_MAX_N:  # plain floats: numpy's cost is per call
            cpas = closest_approach_floats(d, w)
            hs, acts = h.tolist(), act.tolist()
            levels = []
            for (t_i, hor_i, alt_i), h_i, act_i in zip(cpas, hs, acts, strict=True):
                low_i = t_i < box[0] and hor_i < box[1] and alt_i < box[2]
                high_i = h_i <= 0.0 or act_i
                levels.append(THREAT_HIGH if high_i else THREAT_LOW if low_i else THREAT_NONE)
            k = min(range(valid.size), key=lambda i: (-levels[i], hs[i], i))
            t_cpa, d_hor, d_alt = cpas[k]
            level_k, h_k = levels[k], hs[k]
        else:
            cpa = closest_approach(d, w)
            low = cpa.conflict(*box)
            level = np.where((h <= 0.0) | act, THREAT_HIGH, np.where(low, THREAT_LOW, THREAT_NONE))
            k = int(np.lexsort((np.arange(valid.size), h, -level))[0])
            t_cpa, d_hor, d_alt = cpa.t_cpa_s[k], cpa.d_hor_m[k], cpa.d_alt_m[k]
            level_k, h_k = int(level[k]), float(h[k])
        dn, de = float(d[k, 0]), float(d[k, 1])
        return Threat(
            ids[int(valid[k])],
            int(level_k),
            float(h_k),
            float(t_cpa),
            float(d_hor),
            float(d_alt),
            math.hypot(dn, de),
            math.degrees(math.atan2(de, dn)) % 360.0,
        )

    def tick(self, t_s: float, jitter_ms: float = 0.0) -> TickOutput:
        """One control step at time t_s: estimates → barrier rows → QP → setpoint.
        `jitter_ms`: how late the caller started the tick against its schedule (recorded)."""
        t0 = time.perf_counter()
        self.ticks += 1
        packets: list[bytes] = []
        ids, est = self.bank.step(t_s)
        self._last_tracks = (ids, est)
        reason = self._readiness(t_s)
        res: FilterResult | None = None
        u_nom: Arr | None = None
        threat: Threat | None = None
        own: tuple[Arr, Arr] | None = None
        if reason:
            if self.commanding:
                # Spoken (WARNING) only while avoiding; otherwise a notice
                severity = SEVERITY_WARNING if self.intervening else SEVERITY_NOTICE
                self.notices.push(severity, f"Companion stops commanding: {reason}")
                self._event("commanding_stop", reason)
                self._end_episodes()
            self.commanding = False
            self.followed = False  # a mode change while we are not commanding is no override
            self.stream_since_s = None
            if self.takeover is not None and reason != "own state lost":
                self._event("takeover_end", reason)  # kept across a gap in the own state
                self.takeover = None
        else:
            p, v = own = self._own_now(t_s)
            goal = None
            mode = self.cfg.daemon.mode
            if mode == "goal":
                goal = np.asarray(self.cfg.daemon.destination_ned_m, dtype=float)
                u_nom = goal_velocity(p, goal, self.cfg.goal)
            elif mode == "filter":
                assert self.upstream is not None
                u_nom = self.upstream.v_ned_mps
            elif mode == "monitor":  # would the filter change what the vehicle is flying?
                u_nom = v
            if mode == "shield":
                res, u_nom, goal = self._shield(t_s, p, v, est)
            else:
                assert u_nom is not None
                res = self.filter.step(p, v, u_nom, est, goal)
            if mode in ("goal", "filter") or self.takeover is not None:
                packets.append(self.encoder.velocity_setpoint(t_s, res.u_ned_mps))
                self.setpoints_sent += 1
                self._sent.append((t_s, res.u_ned_mps))
                if not self.commanding:
                    self.notices.push(SEVERITY_INFO, "Companion commanding velocity")
                    self._event("commanding_start")
                    self.stream_since_s = t_s
                self.commanding = True
                packets += self._offboard(t_s) if self.takeover is None else self._take_over(t_s)
            threat = self._threats(ids, res, p, v, est.p_ned_m, est.v_ned_mps)
            self._episodes(t_s, res, threat)
            if res.action is Action.BRAKE:
                self.notices.push(SEVERITY_CRITICAL, f"Avoidance braking: {res.reason}"[:50])
            packets += self._collision(t_s, threat)
        if self.mission is not None and self.status is not None:
            packets += self._mission_packets(self.mission.poll(t_s))
        packets += self._outbox
        self._outbox = []
        self.not_ready_reason = reason
        note = self.notices.due(t_s)
        if note is not None:
            packets.append(self.encoder.statustext(*note))
        compute_us = (time.perf_counter() - t0) * 1e6
        events, self._events = self._events, []
        record = self._record(t_s, ids, est, res, u_nom, threat, reason, compute_us, own)
        record["jitter_ms"], record["events"] = jitter_ms, events
        return TickOutput(packets, record)

    def _own_now(self, t_s: float) -> tuple[Arr, Arr]:
        """The own state at the tick's time t_s (the neighbors' time): the last measured one
        flown forward by the vehicle model, under the setpoints we sent where the vehicle
        follows them (OFFBOARD / GUIDED), else at constant velocity."""
        own = self.own
        assert own is not None
        age_s = t_s - own.t_s
        if age_s <= 0.0:  # a state of this tick (PX4's 30 Hz: three ticks in five)
            return own.p_ned_m, own.v_ned_mps
        held: list[tuple[float, Arr]] = []
        st, since = self.status, self.stream_since_s
        if self.commanding and since is not None and st is not None and st.offboard:
            # back to the one in force at the state, within this stream (an earlier one's
            # setpoints are not what the vehicle flew meanwhile)
            for t_sent, u in reversed(self._sent):
                if t_sent < since:
                    break
                held.append((t_sent - own.t_s, u))
                if t_sent <= own.t_s:
                    break
            held.reverse()
        now = predict_state(own.p_ned_m, own.v_ned_mps, age_s, held, self.cfg.vehicle)
        return now.p_ned_m, now.v_ned_mps

    def _shield(self, t_s: float, p: Arr, v: Arr, est: Any) -> tuple[FilterResult, Arr, Arr | None]:
        """Shield mode's tick: (the filter's result, its nominal, its goal). Watching, the
        nominal is the vehicle's own velocity; when the filter would change it while the
        vehicle flies its mission, a takeover starts. Taken over, the nominal flies to the
        mission's current waypoint (else on at the takeover's velocity), and the mission is
        handed back once the filter has passed it for `shield_clear_s`."""
        st = self.status
        assert st is not None and self.mission is not None
        tk = self.takeover
        if tk is None:
            res = self.filter.step(p, v, v, est, None)
            if not (res.intervened and st.mission) or self._yielded:
                return res, v, None
            tk = self.takeover = _Takeover(t_s, st.custom_mode, mode_name(st), v.copy())
            self._event("takeover_start", f"from {tk.from_name}")
            self.mission.refresh()  # its current copy (a new mission may count as many items)
            self.notices.push(SEVERITY_WARNING, f"Shield: taking over from {tk.from_name}")
        goal = self.mission.target_ned_m(self.placement.locate_item)
        u_nom = tk.v_ned_mps if goal is None else goal_velocity(p, goal, self.cfg.goal)
        res = self.filter.step(p, v, u_nom, est, goal)
        if res.intervened:
            tk.clear_since_s = None
        elif tk.clear_since_s is None:
            tk.clear_since_s = t_s
        clear = (
            tk.clear_since_s is not None
            and t_s - tk.clear_since_s >= self.cfg.daemon.shield_clear_s
        )
        if clear and tk.followed_s is not None:
            self._hand_back(tk, st, t_s)
        elif clear:  # it never followed, and no longer needs to: it stays in its mission
            self._drop_takeover("the vehicle did not follow; clear again")
        return res, u_nom, goal

    def _take_over(self, t_s: float) -> list[bytes]:
        """OFFBOARD / GUIDED for the takeover, asked at once (after this tick's setpoint) and
        again every `_TAKEOVER_RETRY_S` until the vehicle follows."""
        tk, st = self.takeover, self.status
        assert tk is not None and st is not None
        if tk.followed_s is not None or t_s - tk.asked_s < _TAKEOVER_RETRY_S:
            return []
        tk.asked_s = self.offboard_requested_s = t_s
        self.we_requested_offboard = True
        return [self.encoder.set_mode(*st.mode_request(offboard=True))]

    def _followed(self, t_s: float) -> None:
        """The vehicle accepted the takeover: its delay measured against the assumed one."""
        tk = self.takeover
        assert tk is not None
        if tk.followed_s is not None:
            return
        tk.followed_s = t_s
        delay = t_s - tk.t_s
        self.takeover_delays_s.append(delay)
        assumed = self.cfg.daemon.takeover_delay_s
        if delay > assumed:
            self._log.warning(
                "takeover took %.2f s, longer than daemon.takeover_delay_s = %.2f s: the "
                "certificate assumed the shorter", delay, assumed,
            )  # fmt: skip
            self.notices.push(SEVERITY_WARNING, f"Shield: takeover took {delay:.1f} s")
        else:
            self._log.info("takeover followed after %.2f s", delay)

    def _hand_back(self, tk: _Takeover, st: VehicleStatus, t_s: float) -> None:
        """Clear: the mode taken over from, asked for (again each `_HAND_BACK_RETRY_S` until
        a HEARTBEAT shows it, `housekeeping`); we stop commanding before the vehicle leaves
        OFFBOARD / GUIDED, so that change is ours, not a pilot's."""
        self._outbox.append(self.encoder.set_mode(*st.request_for(tk.from_custom_mode)))
        self._handing_back = (tk.from_custom_mode, t_s, 1)
        self.notices.push(SEVERITY_INFO, f"Shield: clear, back to {tk.from_name}")
        self._drop_takeover(f"handed back to {tk.from_name}", "handed back")
        self.we_requested_offboard = False

    def _drop_takeover(self, why: str, stop: str = "") -> None:
        """The takeover ends (handed back, the pilot's, not needed): commanding stops."""
        self._event("takeover_end", why)
        if self.commanding:
            self._event("commanding_stop", stop or why)
            if not stop:
                self.notices.push(SEVERITY_WARNING, f"Companion stops commanding: {why}"[:50])
        self._end_episodes()
        self.takeover = None
        self.commanding = False
        self.followed = False
        self.stream_since_s = None

    def _episodes(self, t_s: float, res: FilterResult, threat: Threat | None) -> None:
        """Avoidance and fallback episodes: one event (and for avoidance one STATUSTEXT) at
        the start and one at the end, `_EPISODE_END_S` after the last intervening tick."""
        ep = self._avoiding
        if res.intervened and ep is None:
            ep = self._avoiding = _Episode(threat, self._aircraft_name(threat))
            acting = "goal" if self.commanding else "monitor"  # "would act" when watching
            self.notices.push(SEVERITY_WARNING, _avoidance_text(acting, threat, ep.name))
            self._event("intervention_start", threat.detail() if threat else "")
        if ep is not None and res.intervened:
            dev = float(np.linalg.norm(res.u_ned_mps - res.u_nom_ned_mps))
            ep.deviation_mps = max(ep.deviation_mps, dev)
        if ep is not None and ep.over(res.intervened, t_s):
            last = threat or ep.threat
            self.notices.push(SEVERITY_INFO, _avoidance_text("", last, ep.name, True))
            who = f"{ep.threat.id}: " if ep.threat else ""
            self._event("intervention_end", f"{who}largest deviation {ep.deviation_mps:.1f} m/s")
            self._avoiding = None
            self._yielded = False
        fallback = res.action in (Action.SOFTENED, Action.BRAKE)
        if fallback and self._fallback is None:
            self._fallback = _Episode(threat)
            self._event("fallback_start", f"{res.action.value}: {res.reason}")
        if self._fallback is not None and self._fallback.over(fallback, t_s):
            self._event("fallback_end")
            self._fallback = None

    def _aircraft_name(self, threat: Threat | None) -> str:
        """Its ADS-B callsign if any of its identities has one, else its ICAO address, UAS
        ID, system id or fleet name."""
        if threat is None:
            return ""
        calls = self.decoder.callsigns  # keyed by identity, without a split's suffix
        heard = (calls.get(tracks.base(i), "") for i in self.bank.heard_as(threat.id))
        return next((c for c in heard if c), threat.name)

    @property
    def intervening(self) -> bool:
        """An avoidance episode is open (`_episodes`)."""
        return self._avoiding is not None

    @property
    def fallback(self) -> bool:
        """A fallback (softened or braking) episode is open."""
        return self._fallback is not None

    def _end_episodes(self) -> None:
        """Close open intervention/fallback episodes when commanding stops."""
        if self._avoiding is not None:
            self._event("intervention_end", "not commanding")
            self._avoiding = None
        if self._fallback is not None:
            self._event("fallback_end", "not commanding")
            self._fallback = None

    def _offboard(self, t_s: float) -> list[bytes]:
        d = self.cfg.daemon
        if not d.request_offboard or self.status is None or self.status.offboard:
            return []
        if self.stream_since_s is None or t_s - self.stream_since_s < _STREAM_BEFORE_OFFBOARD_S:
            return []  # stream setpoints before asking for offboard (PX4 refuses otherwise)
        if t_s - self.offboard_requested_s < _OFFBOARD_RETRY_S:
            return []
        self.offboard_requested_s = t_s
        self.we_requested_offboard = True
        return [self.encoder.set_mode(*self.status.mode_request(offboard=True))]

    def _collision(self, t_s: float, threat: Threat | None) -> list[bytes]:
        if (
            threat is None
            or threat.level == THREAT_NONE
            or t_s - self.last_collision_s < _COLLISION_PERIOD_S
        ):
            return []
        self.last_collision_s = t_s
        return [
            self.encoder.collision(
                self.bank.heard_as(threat.id),
                threat.level,
                threat.t_cpa_s,
                threat.d_cpa_hor_m,
                threat.d_cpa_alt_m,
            )
        ]

    def shutdown(self, t_s: float) -> list[bytes]:
        """Leave the vehicle in a defined state: zero velocity, then HOLD if we took offboard."""
        out: list[bytes] = []
        if self.commanding:
            out.append(self.encoder.velocity_setpoint(t_s, np.zeros(3)))
            severity = SEVERITY_WARNING if self.intervening else SEVERITY_NOTICE
            out.append(self.encoder.statustext(severity, "Companion exiting: hold"))
            if self.cfg.daemon.hold_on_exit and self.we_requested_offboard and self.status:
                out.append(self.encoder.set_mode(*self.status.mode_request(offboard=False)))
            self._event("commanding_stop", "exiting")
            self._end_episodes()
        self.commanding = False
        return out

    def take_events(self) -> list[TickEvent]:
        """Events raised outside a tick (shutdown), once."""
        events, self._events = self._events, []
        return events

    # -- record -----------------------------------------------------------------------------
    def _record(
        self,
        t_s: float,
        ids: list[str],
        est: Any,
        res: FilterResult | None,
        u_nom: Arr | None,
        threat: Threat | None,
        reason: str,
        compute_us: float,
        own: tuple[Arr, Arr] | None,
    ) -> TickRecord:
        """The record without `jitter_ms` and `events` (the caller's), which `tick` sets.
        `own`: the own state the filter read (at t_s); None: the last measured one."""
        own_p, own_v = own or ((self.own.p_ned_m, self.own.v_ned_mps) if self.own else (None, None))

        def vec(a: Arr | None) -> list[float] | None:
            return None if a is None else np.asarray(a, dtype=float).tolist()

        neighbors: list[NeighborRecord] = []
        if ids:
            p_est, v_est = est.p_ned_m.tolist(), est.v_ned_mps.tolist()
            bounds = est.bound_m.tolist()
            vert = [0.0] * len(ids) if est.vertical_m is None else est.vertical_m.tolist()
            h = res.h.tolist() if res is not None else None
            active = res.active.tolist() if res is not None else None
            for i, ident in enumerate(ids):
                h_i = None if h is None or not math.isfinite(h[i]) else h[i]
                heard = self.bank.heard_as(ident)
                neighbors.append(
                    {
                        "id": ident,
                        "source": self.bank.source_of(ident),
                        "heard_as": heard,
                        "uas_id": self.bank.uas_id(heard),
                        "p_est_ned_m": p_est[i],
                        "v_est_ned_mps": v_est[i],
                        "bound_m": bounds[i],
                        "bound_vertical_m": vert[i],
                        "h": h_i,
                        "active": active[i] if active is not None else False,
                    }
                )
        return {
            "t_s": t_s,
            "own_p_ned_m": vec(own_p),
            "own_v_ned_mps": vec(own_v),
            "commanding": self.commanding,
            "not_ready": reason,
            "u_nom_ned_mps": vec(res.u_nom_ned_mps) if res is not None else vec(u_nom),
            "u_cmd_ned_mps": vec(res.u_ned_mps) if res is not None else None,
            "action": res.action.value if res is not None else "none",
            "qp_status": res.qp_status.value if res is not None else "not_run",
            "soft_status": res.soft_status.value if res is not None else "not_run",
            "solve_time_us": res.solve_time_us if res is not None else 0.0,
            "compute_us": compute_us,
            "reason": res.reason if res is not None else "",
            "violation_mps": res.violation_mps
            if res is not None and math.isfinite(res.violation_mps)
            else None,
            "neighbors": neighbors,
            "threat": None
            if threat is None
            else {
                "id": threat.id,
                "level": threat.level,
                "t_cpa_s": threat.t_cpa_s,
                "d_cpa_hor_m": threat.d_cpa_hor_m,
            },
            "jitter_ms": 0.0,
            "events": [],
        }
