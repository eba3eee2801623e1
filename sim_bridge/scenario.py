"""Scenario files (TOML): the world a run happens in — own start and goal, intruders.

Schema (unknown keys are rejected with their dotted name):

    name = "paper"                 # free text
    duration_s = 40.0              # run length
    dt_s = 0.02                    # control tick / simulation step
    [own]
    start_ned_m = [n, e, d]
    goal_ned_m = [n, e, d]
    mission_ned_m = [[n, e, d], ...]  # optional: waypoints flown by the autopilot (AUTO)
    [[intruder]]                   # any number
    id = "UAV-1"
    icao = 10485761                # 24-bit ICAO address (ADS-B), 1..0xFFFFFF
    callsign = "UAV1"
    [intruder.motion]
    kind = "straight" | "turning" | "lissajous" | "waypoints" | "random_accel"
         | "head_on" | "crossing"
    ...                            # the fields of that kind, see the *Motion classes
    emitter_type = 14              # ADSB_EMITTER_TYPE (14 = UAV)
    announce = "adsb"              # "adsb": ADSB_VEHICLE; "mavlink": a cooperative system;
                                   # "remote_id": OPEN_DRONE_ID_LOCATION (id_or_mac = id) and
                                   # BASIC_ID (uas_id = id); "utm": UTM_GLOBAL_POSITION
                                   # (uas_id = id)
    sysid = 0                      # its MAVLink system id when announce = "mavlink" (2-255)
    [intruder.report]              # how the intruder is reported (observer, simulator)
    rate_hz, latency_s, pos_noise_m, vel_noise_mps, dropout, velocity_valid,
    altitude_type ("geometric" | "pressure"), altitude_offset_m, bias_m, bias_tau_s, seed
    [[intruder.also]]              # optional: the same aircraft heard on another source
    announce = "remote_id"         # a source other than the intruder's own
    [intruder.also.report]         # its report model (default: [intruder.report], seed + 1)
    [sim]                          # optional: how sim_bridge presents the world
    home_lat_deg, home_lon_deg, home_alt_m, offboard_loss_timeout_s, wind_ned_mps,
    gust_accel_mps2, physics_dt_s, seed, autopilot ("px4" | "ardupilot"), guided_timeout_s,
    mission_speed_mps, mission_accept_radius_m
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from companion.config import VehicleConfig, load_section, read_toml, rng
from companion.core import tracks
from companion.errors import ConfigError, ScenarioError
from companion.link.ardupilot import GUID_TIMEOUT_S
from companion.sources import PRESSURE_ALTITUDE, SIMULATED
from sim_bridge import intruders as im

Triple = tuple[float, float, float]


@dataclass(frozen=True)
class StraightMotion:
    p0_ned_m: Triple
    v_ned_mps: Triple


@dataclass(frozen=True)
class TurningMotion:
    center_ned_m: Triple
    radius_m: float = field(metadata=rng(0.0, None, open_lo=True))
    speed_mps: float = field(metadata=rng(0.0, None))
    phase_deg: float = 0.0
    clockwise: bool = True


@dataclass(frozen=True)
class LissajousMotion:
    center_ned_m: Triple
    amplitude_m: Triple
    omega_rad_s: Triple
    phase_rad: Triple = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class WaypointsMotion:
    points_ned_m: tuple[Triple, ...]
    speed_mps: float = field(metadata=rng(0.0, None, open_lo=True))
    accel_max_mps2: float = field(default=2.0, metadata=rng(0.0, None, open_lo=True))
    loop: bool = True


@dataclass(frozen=True)
class RandomAccelMotion:
    p0_ned_m: Triple
    v0_ned_mps: Triple
    accel_std_mps2: float = field(metadata=rng(0.0, None))
    accel_max_mps2: float = field(metadata=rng(0.0, None))
    speed_max_mps: float = field(metadata=rng(0.0, None, open_lo=True))
    seed: int = 0
    corr_time_s: float = field(default=2.0, metadata=rng(0.0, None, open_lo=True))


@dataclass(frozen=True)
class EncounterMotion:
    """Straight intruder placed relative to the own start→goal line flown at `own_speed_mps`."""

    speed_mps: float = field(metadata=rng(0.0, None))
    meet_time_s: float = field(metadata=rng(0.0, None))
    own_speed_mps: float = field(metadata=rng(0.0, None, open_lo=True))
    angle_deg: float = 180.0
    lateral_offset_m: float = 0.0


_MOTION_KINDS: dict[str, type[Any]] = {
    "straight": StraightMotion,
    "turning": TurningMotion,
    "lissajous": LissajousMotion,
    "waypoints": WaypointsMotion,
    "random_accel": RandomAccelMotion,
    "head_on": EncounterMotion,
    "crossing": EncounterMotion,
}


@dataclass(frozen=True)
class ReportModel:
    """How an intruder's position reaches the companion (ADS-B-like)."""

    rate_hz: float = field(default=2.0, metadata=rng(0.0, 100.0, open_lo=True))
    latency_s: float = field(default=0.0, metadata=rng(0.0, 10.0))
    pos_noise_m: float = field(default=0.0, metadata=rng(0.0, 1000.0))
    # GNSS-like slowly varying error on top of the white noise: a first-order Gauss-Markov
    # bias per axis of stationary σ `bias_m` and correlation time `bias_tau_s`.
    bias_m: float = field(default=0.0, metadata=rng(0.0, 1000.0))
    bias_tau_s: float = field(default=60.0, metadata=rng(0.0, 1e5, open_lo=True))
    vel_noise_mps: float = field(default=0.0, metadata=rng(0.0, 100.0))
    dropout: float = field(default=0.0, metadata=rng(0.0, 0.99))
    velocity_valid: bool = True
    altitude_type: Literal["geometric", "pressure"] = "geometric"
    # A pressure altitude's constant offset from the true height (m, up positive; a QNH
    # off by 1 hPa is ≈ 8 m): the reported altitude is the true one plus this.
    altitude_offset_m: float = field(default=0.0, metadata=rng(-1e4, 1e4))
    seed: int = 0

    def __post_init__(self) -> None:
        if self.altitude_offset_m and self.altitude_type != "pressure":  # load_section names it
            raise ValueError("altitude_offset_m needs altitude_type = 'pressure'")


@dataclass(frozen=True)
class SimSpec:
    """How `sim_bridge` presents the world: home position, PX4 behaviour, wind."""

    home_lat_deg: float = field(default=47.397742, metadata=rng(-90.0, 90.0))
    home_lon_deg: float = field(default=8.545594, metadata=rng(-180.0, 180.0))
    home_alt_m: float = field(default=488.0, metadata=rng(-500.0, 9000.0))
    offboard_loss_timeout_s: float = field(default=1.0, metadata=rng(0.0, 60.0, open_lo=True))
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_accel_mps2: float = field(default=0.0, metadata=rng(0.0, 20.0))
    physics_dt_s: float = field(default=0.01, metadata=rng(0.0, 0.1, open_lo=True))
    seed: int = 0
    # The geoid's height above the ellipsoid (m) that Remote ID's geodetic altitude carries:
    # the companion's `traffic.geoid_height_m` should say the same.
    geoid_height_m: float = field(default=0.0, metadata=rng(-120.0, 100.0))
    # Model mismatch: the simulated vehicle's velocity-loop time constant (None: the model's)
    # and its acceleration and speed limits as multiples of the [vehicle] model it is given
    # (1 = the companion's own model). The campaign draws them; the companion is never told.
    vehicle_tau_s: float | None = field(default=None, metadata=rng(0.0, 2.0, open_lo=True))
    # "lag": the companion's own first-order model; "cascade": a PX4-like cascaded velocity
    # loop (PI, attitude lag, jerk and tilt limits; sim_bridge.cascade).
    vehicle_model: Literal["lag", "cascade"] = "lag"
    # Which autopilot the simulator speaks: PX4 (OFFBOARD, custom main/sub modes, offboard-
    # loss failsafe to Hold after offboard_loss_timeout_s) or ArduCopter (GUIDED, Copter mode
    # numbers, a velocity target older than guided_timeout_s dropped: stop and hold).
    autopilot: Literal["px4", "ardupilot"] = "px4"
    guided_timeout_s: float = field(default=GUID_TIMEOUT_S, metadata=rng(0.0, 60.0, open_lo=True))
    accel_scale: float = field(default=1.0, metadata=rng(0.0, 10.0, open_lo=True))
    # Missions (AUTO.MISSION / AUTO): the cruise speed between waypoints (PX4's MPC_XY_CRUISE,
    # ArduCopter's WPNAV_SPEED) and the acceptance radius of an item without its own (param2).
    mission_speed_mps: float = field(default=5.0, metadata=rng(0.0, 50.0, open_lo=True))
    mission_accept_radius_m: float = field(default=2.0, metadata=rng(0.0, 1000.0, open_lo=True))
    speed_scale: float = field(default=1.0, metadata=rng(0.0, 10.0, open_lo=True))

    def truth_vehicle(self, model: VehicleConfig) -> VehicleConfig:
        """The vehicle the simulator flies, given the model the companion is configured with
        (one lag: not the interval the companion's certificate covers)."""
        return dataclasses.replace(
            model,
            tau_s=model.tau_s if self.vehicle_tau_s is None else self.vehicle_tau_s,
            tau_min_s=None,
            tau_max_s=None,
            accel_hor_max_mps2=model.accel_hor_max_mps2 * self.accel_scale,
            accel_vert_max_mps2=model.accel_vert_max_mps2 * self.accel_scale,
            speed_hor_max_mps=model.speed_hor_max_mps * self.speed_scale,
            speed_vert_max_mps=model.speed_vert_max_mps * self.speed_scale,
        )


@dataclass(frozen=True)
class OwnSpec:
    start_ned_m: Triple
    goal_ned_m: Triple
    # A mission (local NED waypoints): `companion sitl` uploads it as a ground station would
    # (the mission protocol), starts it in AUTO.MISSION / AUTO and flies the companion in
    # shield mode; goal_ned_m should be its last waypoint.
    mission_ned_m: tuple[Triple, ...] = ()


@dataclass(frozen=True)
class IntruderSpec:
    id: str
    motion_kind: str
    motion: Any
    report: ReportModel
    icao: int = 0
    callsign: str = ""
    emitter_type: int = 14  # ADSB_EMITTER_TYPE_UAV
    # "adsb" (ADSB_VEHICLE), "mavlink" (own sysid, GLOBAL_POSITION_INT), "remote_id"
    # (OPEN_DRONE_ID_LOCATION with id_or_mac = id) or "utm" (UTM_GLOBAL_POSITION, uas_id = id)
    announce: str = "adsb"
    sysid: int = 0
    # The same aircraft heard on other sources: (announce, report model) each.
    also: tuple[tuple[str, ReportModel], ...] = ()

    @property
    def sources(self) -> tuple[tuple[str, ReportModel], ...]:
        """Every (announce, report model) this aircraft is heard on, its own first."""
        return ((self.announce, self.report), *self.also)

    def identity(self, announce: str) -> str:
        """The track id the companion gives this aircraft as heard on `announce`."""
        if announce == "remote_id":
            return tracks.remote_id(self.id.encode()[:20])
        if announce == "utm":
            return tracks.utm(self.id.encode()[:18])
        return tracks.adsb(self.icao) if announce == "adsb" else tracks.cooperative(self.sysid)

    @property
    def track_id(self) -> str:
        """The id the companion gives this intruder's track (its own source's)."""
        return self.identity(self.announce)

    @property
    def track_ids(self) -> tuple[str, ...]:
        """Every identity this aircraft is heard under (one track once associated)."""
        return tuple(self.identity(a) for a, _ in self.sources)


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    dt_s: float
    own: OwnSpec
    intruders: tuple[IntruderSpec, ...]
    sim: SimSpec = field(default_factory=SimSpec)

    def build_motions(self) -> list[im.IntruderMotion]:
        """Fresh motion models (truth) for each intruder, in file order."""
        return [_build_motion(s, self.own) for s in self.intruders]


def _build_motion(spec: IntruderSpec, own: OwnSpec) -> im.IntruderMotion:
    m = spec.motion
    arr = np.asarray
    if isinstance(m, StraightMotion):
        return im.Straight(arr(m.p0_ned_m), arr(m.v_ned_mps))
    if isinstance(m, TurningMotion):
        return im.Turning(arr(m.center_ned_m), m.radius_m, m.speed_mps, m.phase_deg, m.clockwise)
    if isinstance(m, LissajousMotion):
        return im.Lissajous(
            arr(m.center_ned_m), arr(m.amplitude_m), arr(m.omega_rad_s), arr(m.phase_rad)
        )
    if isinstance(m, WaypointsMotion):
        return im.Waypoints(arr(m.points_ned_m), m.speed_mps, m.accel_max_mps2, m.loop)
    if isinstance(m, RandomAccelMotion):
        return im.RandomAccel(
            arr(m.p0_ned_m),
            arr(m.v0_ned_mps),
            m.accel_std_mps2,
            m.accel_max_mps2,
            m.speed_max_mps,
            m.seed,
            m.corr_time_s,
        )
    if isinstance(m, EncounterMotion):
        start, goal = arr(own.start_ned_m, dtype=float), arr(own.goal_ned_m, dtype=float)
        path = goal - start
        own_v = path / np.linalg.norm(path) * m.own_speed_mps
        angle = 180.0 if spec.motion_kind == "head_on" else m.angle_deg
        return im.crossing(start, own_v, m.speed_mps, m.meet_time_s, angle, m.lateral_offset_m)
    raise ScenarioError(f"intruder {spec.id!r}: unknown motion {m!r}")  # pragma: no cover


def parse_scenario(data: dict[str, Any], source: str = "scenario") -> Scenario:
    """Validate a parsed scenario mapping."""
    data = dict(data)
    known = {"name", "duration_s", "dt_s", "own", "intruder", "sim"}
    for key in data:
        if key not in known:
            raise ConfigError(f"{source}: unknown key {key!r}; known keys: {sorted(known)}")
    for key in ("name", "duration_s", "own"):
        if key not in data:
            raise ConfigError(f"{source}: missing required key {key!r}")

    @dataclass(frozen=True)
    class _Top:
        name: str
        duration_s: float = field(metadata=rng(0.0, 1e6, open_lo=True))
        dt_s: float = field(default=0.02, metadata=rng(0.0, 1.0, open_lo=True))

    top = load_section(_Top, {k: data[k] for k in ("name", "duration_s", "dt_s") if k in data})
    own = load_section(OwnSpec, data["own"], prefix="own")
    raw_intruders = data.get("intruder", [])
    if not isinstance(raw_intruders, list):
        raise ConfigError(f"{source}: 'intruder' must be an array of tables ([[intruder]])")
    specs: list[IntruderSpec] = []
    seen: set[str] = set()
    for i, raw in enumerate(raw_intruders):
        prefix = f"intruder[{i}]"
        if not isinstance(raw, dict):
            raise ConfigError(f"{prefix} must be a table")
        allowed = {
            "id",
            "icao",
            "callsign",
            "motion",
            "report",
            "emitter_type",
            "announce",
            "sysid",
            "also",
        }
        for key in raw:
            if key not in allowed:
                raise ConfigError(f"unknown key {prefix}.{key!r}; known keys: {sorted(allowed)}")
        ident = raw.get("id")
        if not isinstance(ident, str) or not ident:
            raise ConfigError(f"{prefix}.id must be a non-empty string")
        if ident in seen:
            raise ScenarioError(f"{prefix}.id {ident!r} is used twice")
        seen.add(ident)
        icao = raw.get("icao", 0)
        if isinstance(icao, bool) or not isinstance(icao, int) or not 0 <= icao <= 0xFFFFFF:
            raise ConfigError(f"{prefix}.icao must be an integer in [0, 0xFFFFFF]")
        callsign = raw.get("callsign", "")
        if not isinstance(callsign, str) or len(callsign) > 8:
            raise ConfigError(f"{prefix}.callsign must be a string of at most 8 characters")
        emitter = raw.get("emitter_type", 14)
        if isinstance(emitter, bool) or not isinstance(emitter, int) or not 0 <= emitter <= 19:
            raise ConfigError(f"{prefix}.emitter_type must be an ADSB_EMITTER_TYPE in [0, 19]")
        sysid = raw.get("sysid", 0)
        if isinstance(sysid, bool) or not isinstance(sysid, int) or not 0 <= sysid <= 255:
            raise ConfigError(f"{prefix}.sysid must be an integer in [0, 255]")
        announce = _announce(raw.get("announce", "adsb"), prefix, ident, icao, sysid)
        motion_raw = dict(raw.get("motion", {}))
        kind = motion_raw.pop("kind", None)
        if kind not in _MOTION_KINDS:
            raise ConfigError(
                f"{prefix}.motion.kind = {kind!r} is not one of {sorted(_MOTION_KINDS)}"
            )
        motion: Any = load_section(_MOTION_KINDS[kind], motion_raw, prefix=f"{prefix}.motion")
        report = load_section(ReportModel, raw.get("report", {}), prefix=f"{prefix}.report")
        _check_altitude_type(report, announce, f"{prefix}.report")
        also = _also(raw.get("also", []), prefix, report, (announce,), ident, icao, sysid)
        specs.append(
            IntruderSpec(
                ident, kind, motion, report, icao, callsign, emitter, announce, sysid, also
            )
        )
    sim = load_section(SimSpec, data.get("sim", {}), prefix="sim")
    return Scenario(top.name, top.duration_s, top.dt_s, own, tuple(specs), sim)


def _announce(announce: object, prefix: str, ident: str, icao: int, sysid: int) -> str:
    """A checked `announce` value: the source exists and the aircraft has its identity."""
    if announce not in SIMULATED:
        raise ConfigError(f"{prefix}.announce = {announce!r} is not one of {list(SIMULATED)}")
    assert isinstance(announce, str)
    if announce == "remote_id" and len(ident.encode()) > 20:
        raise ConfigError(f"{prefix}.id must be at most 20 bytes when announce = 'remote_id'")
    if announce == "utm" and len(ident.encode()) > 18:
        raise ConfigError(f"{prefix}.id must be at most 18 bytes when announce = 'utm'")
    if announce == "mavlink" and not 2 <= sysid <= 255:
        raise ConfigError(f"{prefix}.sysid must be in [2, 255] when announce = 'mavlink'")
    if announce == "adsb" and not 1 <= icao <= 0xFFFFFF:
        raise ConfigError(f"{prefix}.icao must be in [1, 0xFFFFFF] for an ADS-B intruder")
    return announce


def _also(
    raw: object,
    prefix: str,
    report: ReportModel,
    used: tuple[str, ...],
    ident: str,
    icao: int,
    sysid: int,
) -> tuple[tuple[str, ReportModel], ...]:
    """The `[[intruder.also]]` sources: each another source than those before it."""
    if not isinstance(raw, list):
        raise ConfigError(f"{prefix}.also must be an array of tables")
    out: list[tuple[str, ReportModel]] = []
    for j, entry in enumerate(raw):
        where = f"{prefix}.also[{j}]"
        if not isinstance(entry, dict):
            raise ConfigError(f"{where} must be a table")
        for key in entry:
            if key not in ("announce", "report"):
                raise ConfigError(
                    f"unknown key {where}.{key!r}; known keys: ['announce', 'report']"
                )
        announce = _announce(entry.get("announce"), where, ident, icao, sysid)
        if announce in used:
            raise ConfigError(
                f"{where}.announce = {announce!r}: the aircraft is already heard on it"
            )
        used = (*used, announce)
        given = entry.get("report")
        if given is not None:
            model = load_section(ReportModel, given, prefix=f"{where}.report")
            _check_altitude_type(model, announce, f"{where}.report")
        else:  # the parent's report model; a source without pressure altitude reports height
            model = dataclasses.replace(report, seed=report.seed + 1 + j)
            if announce not in PRESSURE_ALTITUDE:
                model = dataclasses.replace(model, altitude_type="geometric", altitude_offset_m=0.0)
        out.append((announce, model))
    return tuple(out)


def _check_altitude_type(model: ReportModel, announce: str, where: str) -> None:
    if model.altitude_type == "pressure" and announce not in PRESSURE_ALTITUDE:
        raise ConfigError(
            f"{where}.altitude_type = 'pressure': announce = {announce!r} sends a geometric "
            f"height (only {list(PRESSURE_ALTITUDE)} carry a pressure altitude)"
        )


def with_autopilot(scenario: Scenario, autopilot: str) -> Scenario:
    """The same world with the simulator speaking another autopilot ("px4", "ardupilot")."""
    if autopilot not in ("px4", "ardupilot"):
        raise ConfigError(f"autopilot = {autopilot!r} is not one of ['px4', 'ardupilot']")
    choice: Literal["px4", "ardupilot"] = "ardupilot" if autopilot == "ardupilot" else "px4"
    return dataclasses.replace(scenario, sim=dataclasses.replace(scenario.sim, autopilot=choice))


def load_scenario(path: Path) -> Scenario:
    return parse_scenario(read_toml(path), source=str(path))
