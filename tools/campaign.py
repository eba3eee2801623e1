"""`companion campaign`: seeded Monte Carlo encounters, baselines and fault injection.

A spec (TOML, `CampaignSpec`) states the design envelope and what to draw. Encounter `i`
is a pure function of (spec, i) and the companion configuration the spec names:
`generate(spec, i, cfg=cfg)` builds its scenario, configuration changes and fault from
`numpy.random.default_rng([spec.seed, i])`, drawn again (same class) from
[spec.seed, i, 100 + attempt] while an intruder starts too close for the own vehicle to
react (`start_margins_m`) or is first reported outside its certificate (`birth_h_m`), so
any encounter is replayed by its index
(`companion campaign --spec F --replay I`). Each encounter is flown
in lockstep (`tools.sitl.Lockstep`: the simulator's MAVLink bytes through the
companion's decoder, tick and encoder, as in flight) once per method, plus once with the
companion deaf to traffic (`nominal`: the mission's own path, for the overheads and for
whether the encounter was a conflict at all). Metrics are measured in memory from the
simulator's ground truth, so a campaign writes no flight logs; a replay writes them.

Methods: `ours` (the configuration as given), `raw_cbf` (CBF on the last raw report: no
observer, no bound), `paper` (the paper as printed: bound (21), no lag model), `cpa_switch`
(ArduPilot AP_Avoidance style, `companion.core.cpa`).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
import platform
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as M

from companion.config import (
    CompanionConfig,
    TrafficConfig,
    load_config,
    load_section,
    read_toml,
    rng,
)
from companion.core.barrier import barrier_rows, q_distance, q_weights
from companion.core.observer import EstimatorBank
from companion.core.report import NeighborReport
from companion.errors import ConfigError
from companion.geodesy import LocalFrame
from companion.link.codec import adsb_measured_s
from companion.logs.flightlog import json_safe
from companion.sources import SOURCES
from sim_bridge.scenario import (
    IntruderSpec,
    OwnSpec,
    RandomAccelMotion,
    ReportModel,
    Scenario,
    SimSpec,
    StraightMotion,
    TurningMotion,
)

from .risk import clopper_pearson, risk_ratio
from .sitl import LinkFaults, Lockstep

Arr = NDArray[np.float64]
Span = tuple[float, float]

GEOMETRIES = (
    "head_on",
    "crossing",
    "overtaking",
    "converging",
    "maneuvering",
    "loitering",
    "vertical",
)
FAULTS = (
    "adsb_burst_loss",
    "frozen_report",
    "position_jump",
    "duplicate_icao",
    "own_state_loss",
    "link_loss",
    "boxed_in",
    "clock_jump",
    "multi_source",
)
METHODS = ("ours", "raw_cbf", "paper", "cpa_switch")

EXPECTED: dict[str, str] = {
    "adsb_burst_loss": "no loss of separation (the bound grows while reports are missing)",
    "frozen_report": "no loss of separation (a repeated report is not mistaken for a stop)",
    "position_jump": "no loss of separation (one report 50 m off)",
    "duplicate_icao": "no loss of separation (two aircraft under one ICAO address)",
    "own_state_loss": "no setpoint from stale own state; commanding again ≤ 1 s after it returns",
    "link_loss": "no setpoint from stale own state; commanding again ≤ 1 s after the link returns",
    "boxed_in": "every setpoint finite and within limits; the fallback engages",
    "clock_jump": "the companion's monotonic clock jumps 1-5 s ahead (VM pause): every setpoint "
    "finite and within limits; commanding again ≤ 2 s after the jump",
    "multi_source": "several converging intruders, each heard on ADS-B and on Remote ID: no loss "
    "of separation, and no track ever fuses two aircraft",
}

_ADSB_ID = M.MAVLINK_MSG_ID_ADSB_VEHICLE
_LOCAL_POS_ID = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED


@dataclass(frozen=True)
class Envelope:
    """Ranges [lo, hi] of every drawn quantity. As `envelope`: the design envelope the
    safety claim is made for; as `sample`: what is drawn (may reach outside, labelled)."""

    own_speed_mps: Span = (4.0, 10.0)
    intruder_speed_mps: Span = (0.0, 12.0)
    intruder_accel_mps2: Span = (0.0, 1.5)  # the bundled barrier.neighbor_accel_max_mps2
    intruders: Span = (2.0, 10.0)  # converging class
    report_rate_hz: Span = (0.5, 5.0)
    latency_s: Span = (0.0, 1.0)
    noise_m: Span = (0.0, 5.0)
    dropout: Span = (0.0, 0.5)
    tau_s: Span = (0.2, 0.5)  # the simulated vehicle's (the companion keeps its configured τ)
    wind_mps: Span = (0.0, 5.0)
    accel_scale: Span = (0.8, 1.2)  # simulated acceleration limits / the configured ones
    speed_scale: Span = (0.8, 1.2)  # simulated speed limits / the configured ones
    # |offset| of a pressure altitude from the true height (`pressure_share`); as the
    # envelope, within the bound the decoder states for it (`load_spec` checks)
    altitude_offset_m: Span = (0.0, TrafficConfig().pressure_altitude_extra_m)
    # The single straight intruder's (head_on, crossing, overtaking, vertical geometries,
    # and the fault classes flown on them) horizontal miss distance at the unmitigated
    # closest approach (own vehicle on its mission at its speed), drawn in this range on a
    # side drawn at random; None: the lateral offset of ±0.8 r_min at the meeting point.
    miss_distance_m: Span | None = None
    # ... and its vertical offset at the meeting time (up or down at random); None: none.
    vertical_miss_m: Span | None = None

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            span = getattr(self, f.name)
            if span is None:
                continue
            lo, hi = span
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ConfigError(f"{f.name} = [{lo}, {hi}] must be finite with lo ≤ hi")
        for name in ("altitude_offset_m", "miss_distance_m", "vertical_miss_m"):
            span = getattr(self, name)
            if span is not None and span[0] < 0.0:
                raise ConfigError(f"{name} = {list(span)}: a magnitude, ≥ 0")

    def contains(self, params: dict[str, float]) -> bool:
        """Whether every drawn quantity lies in its range (a range of None bounds nothing)."""
        for key, value in params.items():
            span = getattr(self, key)
            if span is not None and not span[0] - 1e-9 <= value <= span[1] + 1e-9:
                return False
        return True


@dataclass(frozen=True)
class CampaignSpec:
    """A campaign file. `classes` weights geometry and fault classes (name → weight ≥ 0);
    `config` is the companion configuration (relative to the spec file)."""

    name: str = "campaign"
    encounters: int = field(default=100, metadata=rng(1, 10_000_000))
    seed: int = 1
    config: str = "../companion.toml"
    methods: tuple[str, ...] = METHODS
    meet_time_s: Span = (12.0, 18.0)
    goal_time_s: float = field(default=32.0, metadata=rng(10.0, 600.0))
    velocity_valid_share: float = field(default=0.8, metadata=rng(0.0, 1.0))
    # True: the companion flies its configured [vehicle] while the simulated vehicle's τ and
    # limits are drawn (`tau_s`, `accel_scale`, `speed_scale`). False: the campaigns before
    # issue 15 (the drawn τ handed to the companion, the simulated vehicle its own model).
    model_mismatch: bool = True
    # With model mismatch: the share of encounters whose simulated vehicle is the PX4-like
    # cascaded velocity loop (sim_bridge.cascade) instead of a first-order lag.
    cascade_share: float = field(default=0.5, metadata=rng(0.0, 1.0))
    # The share of ADS-B intruders (those heard on no other source) whose reports carry a
    # pressure altitude, offset from the true height by ±`altitude_offset_m` of the draw
    # box (`[sample]`, else `[envelope]`). Drawn on a stream of its own: the encounters are
    # those of the same seed without it.
    pressure_share: float = field(default=0.0, metadata=rng(0.0, 1.0))
    envelope: Envelope = field(default_factory=Envelope)
    sample: Envelope | None = None
    classes: dict[str, float] = field(default_factory=lambda: dict.fromkeys(GEOMETRIES, 1.0))

    def __post_init__(self) -> None:
        for m in self.methods:
            if m not in METHODS:
                raise ConfigError(f"methods: unknown method {m!r}; known: {list(METHODS)}")
        for k, w in self.classes.items():
            if k not in GEOMETRIES + FAULTS:
                raise ConfigError(f"classes: unknown class {k!r}; known: {[*GEOMETRIES, *FAULTS]}")
            if not (math.isfinite(w) and w >= 0):
                raise ConfigError(f"classes.{k} = {w!r} must be a weight ≥ 0")
        if not any(w > 0 for w in self.classes.values()):
            raise ConfigError("classes: every weight is zero")

    @property
    def draw(self) -> Envelope:
        return self.sample or self.envelope


def load_spec(path: Path) -> tuple[CampaignSpec, CompanionConfig]:
    """A campaign spec and the companion configuration it names."""
    data = read_toml(path)
    classes = data.pop("classes", None)
    spec = load_section(CampaignSpec, data, prefix="")
    if classes is not None:
        if not isinstance(classes, dict):
            raise ConfigError("classes must be a table of weights")
        weights = {}
        for k, w in classes.items():
            if isinstance(w, bool) or not isinstance(w, int | float):
                raise ConfigError(f"classes.{k} must be a number")
            weights[k] = float(w)
        spec = dataclasses.replace(spec, classes=weights)
    cfg_path = (path.parent / spec.config).resolve()
    cfg = load_config(cfg_path)
    stated = cfg.traffic.pressure_altitude_extra_m
    if spec.pressure_share > 0.0 and spec.envelope.altitude_offset_m[1] > stated:
        raise ConfigError(
            f"envelope.altitude_offset_m reaches {spec.envelope.altitude_offset_m[1]} m, past the "
            f"pressure altitude's stated bound traffic.pressure_altitude_extra_m = {stated} m: "
            "no claim can be made there"
        )
    return spec, cfg


# -- encounters ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Encounter:
    index: int
    cls: str  # geometry or fault class
    scenario: Scenario
    params: dict[str, float]  # the drawn quantities that the envelope bounds
    in_envelope: bool
    tau_s: float | None  # the vehicle lag handed to the companion (None: its configured τ)
    cruise_mps: float
    meet_time_s: float
    fault: dict[str, Any]
    # Draws of this encounter's class refused before this one, by reason (`generate`)
    rejected_draws: dict[str, int] = field(default_factory=dict)
    # Why the draw cannot happen (`start_margins_m`), when it was not redrawn (a search's
    # point); None: it can, or it was not checked
    invalid: str | None = None


def _u(g: Draws, span: Span) -> float:
    return float(g.uniform(span[0], span[1]))


def _report(g: Draws, d: Envelope, share_vel: float, seed: int) -> ReportModel:
    noise = _u(g, d.noise_m)
    return ReportModel(
        rate_hz=_u(g, d.report_rate_hz),
        latency_s=_u(g, d.latency_s),
        pos_noise_m=noise,
        vel_noise_mps=noise / 5.0,
        dropout=min(_u(g, d.dropout), 0.99),
        velocity_valid=bool(g.uniform() < share_vel),
        seed=seed,
    )


def _t3(a: Arr) -> tuple[float, float, float]:
    return float(a[0]), float(a[1]), float(a[2])


def _straight(meet: Arr, v: Arr, t: float) -> StraightMotion:
    return StraightMotion(_t3(meet - v * t), _t3(v))


class Draws(Protocol):
    """What `generate` draws from: numpy's Generator, or the falsification search's point."""

    def uniform(self, low: float = 0.0, high: float = 1.0, /) -> Any: ...
    def choice(self, a: Any, /, *, p: Any = None) -> Any: ...
    def integers(self, high: int, /) -> Any: ...


MAX_DRAWS = 200  # draws of one encounter's class before `generate` gives up
TOO_CLOSE = "intruder too close at start"
BORN_OUTSIDE = "first report outside its certificate"


def start_margins_m(sc: Scenario, cfg: CompanionConfig) -> list[float]:
    """Per intruder: its Q-distance from the own start at t = 0 less what the own vehicle
    needs there to react from rest, r_h + b0 + (δ + τ) c + c²/(2 a_b) (≥ 0: the encounter
    can be flown safely at all). c is the intruder's closing speed towards the own start
    (≥ 0, the rate at which that Q-distance falls) plus barrier.velocity_error_mps; δ is
    barrier.reaction_delay_s, τ vehicle.tau_s, a_b barrier.brake_hor_mps2 (with two or
    more intruders the crowded deceleration, where the configuration has a crowd rule: the
    rows plan it there; stricter than needed, since a start inside the crowded margin but
    outside the other keeps its certificate at the larger one) and r_h barrier.r_h_m of
    `cfg` (the configuration the spec names,
    not a method's variant). b0,
    the bound the first report starts from, is the 95 % accuracy `cfg.traffic` states for
    the intruder's source (its `companion.sources` accuracy key); for an aircraft heard on
    several sources, the smallest of theirs (the best the companion can hold it to)."""
    bar, tau = cfg.barrier, cfg.vehicle.tau_s
    a_b = bar.brake_hor_mps2
    if len(sc.intruders) > 1 and bar.brake_accel_hor_crowded_mps2 is not None:
        a_b = min(a_b, bar.brake_accel_hor_crowded_mps2)
    own = np.asarray(sc.own.start_ned_m, dtype=float)
    qw = q_weights(bar)
    out = []
    for spec_i, motion in zip(sc.intruders, sc.build_motions(), strict=True):
        d = np.asarray(motion.p_ned_m, dtype=float) - own
        dist_m = float(q_distance(d, bar))
        rate = float(np.dot(qw * d, motion.v_ned_mps)) / dist_m if dist_m > 0.0 else -math.inf
        c_mps = max(0.0, -rate) + bar.velocity_error_mps
        if not math.isfinite(c_mps):
            c_mps = float(np.linalg.norm(motion.v_ned_mps)) + bar.velocity_error_mps
        b0_m = min(getattr(cfg.traffic, SOURCES[a].accuracy_key) for a, _ in spec_i.sources)
        react_s = bar.reaction_delay_s + tau
        need_m = bar.r_h_m + b0_m + react_s * c_mps + c_mps**2 / (2.0 * a_b)
        out.append(dist_m - need_m)
    return out


def birth_h_m(sc: Scenario, cfg: CompanionConfig) -> list[float]:
    """Per intruder: the certificate's h (`barrier_rows`) at the own start, from rest, for
    its first report at t = 0 as the companion holds it: exact, dated as the decoder dates
    ADS-B (`adsb_latency_s` and half the hidden second earlier), with its source's
    configured accuracies, altitude offset bound and speed bound, a velocity where its
    reports carry one (Remote ID and UTM state their own accuracies: the configured ones,
    their worst, make this stricter there). Each source's first report starts a track of
    its own, so an aircraft heard on several has the smallest. Below 0 the track is born
    outside its certificate (docs/design.md §4.5, "Where a softened tick comes from")."""
    tr, bar, filt = cfg.traffic, cfg.barrier, cfg.filter
    own = np.asarray(sc.own.start_ned_m, dtype=float)
    extra_m = {"adsb": tr.pressure_altitude_extra_m, "remote_id": tr.remote_id_baro_extra_m}
    out = []
    for spec_i, motion in zip(sc.intruders, sc.build_motions(), strict=True):
        worst = math.inf
        for announce, model in spec_i.sources:
            src = SOURCES[announce]
            t_meas_s, half_s = adsb_measured_s(tr, 0.0, 0.0) if announce == "adsb" else (0.0, 0.0)
            rep = NeighborReport(
                spec_i.identity(announce),
                t_meas_s,
                np.asarray(motion.p_ned_m, dtype=float),
                np.asarray(motion.v_ned_mps, dtype=float) if model.velocity_valid else None,
                getattr(tr, src.accuracy_key),
                announce,
                getattr(tr, src.velocity_accuracy_key),
                half_s,
                extra_m.get(announce, 0.0) if model.altitude_type == "pressure" else 0.0,
                tr.speed_max(announce, spec_i.emitter_type),
            )
            bank = EstimatorBank(cfg.estimator, bar.velocity_error_mps, bar.neighbor_accel_max_mps2)
            bank.ingest(rep, 0.0)
            _, est = bank.step(0.0)
            if est.n:  # a report the bank refuses starts no track and asks for no row
                rows = barrier_rows(own, np.zeros(3), est, filt.barrier, filt.vehicle)
                worst = min(worst, float(rows.h[0]))
        out.append(worst)
    return out


def impossible(enc: Encounter, cfg: CompanionConfig) -> tuple[str, float] | None:
    """Why an encounter cannot happen and by how much (m), or None: an intruder too close
    to react to (`start_margins_m`), or, in a geometry class, first reported outside its
    certificate (`birth_h_m`; a fault class may start there on purpose: boxed_in's eight
    intruders are for the fallback)."""
    short_m = -min(start_margins_m(enc.scenario, cfg), default=0.0)
    if short_m > 0.0:
        return TOO_CLOSE, short_m
    if enc.cls not in FAULTS:
        short_m = -min(birth_h_m(enc.scenario, cfg), default=0.0)
        if short_m > 0.0:
            return BORN_OUTSIDE, short_m
    return None


def generate(
    spec: CampaignSpec,
    index: int,
    draws: Draws | None = None,
    cfg: CompanionConfig | None = None,
) -> Encounter:
    """Encounter `index` of `spec` (deterministic). With `draws`, every random quantity is
    taken from it instead (tools.search: a point of the encounter space).

    With `cfg` (the companion configuration the spec names), a draw in which an intruder
    starts too close to react to (`start_margins_m` < 0) or is first reported outside its
    certificate (`birth_h_m` < 0) is refused: the class stays the
    one drawn and the rest is drawn again from stream [seed, index, 100 + attempt], up to
    `MAX_DRAWS` times (`rejected_draws` counts the refusals). With `draws` there is no
    redraw: the encounter is marked `invalid`. Without `cfg`, nothing is checked."""
    if draws is not None:
        enc = _draw(spec, index, draws, None)
        why = None if cfg is None else impossible(enc, cfg)
        return enc if why is None else dataclasses.replace(enc, invalid=why[0])
    rejected = Counter[str]()
    cls: str | None = None
    for attempt in range(MAX_DRAWS):
        key = [spec.seed, index] if attempt == 0 else [spec.seed, index, 100 + attempt]
        enc = _draw(spec, index, key, cls)
        if cfg is None:
            return enc
        cls = enc.cls
        why = impossible(enc, cfg)
        if why is None:
            return dataclasses.replace(enc, rejected_draws=dict(rejected))
        rejected[f"{cls}: {why[0]}"] += 1
    raise ConfigError(
        f"encounter {index} of {spec.name}: no draw of class {cls!r} in {MAX_DRAWS} has every "
        "intruder far enough from the own start to react and first reported inside its "
        "certificate (tools.campaign.start_margins_m, birth_h_m)"
    )


def _draw(spec: CampaignSpec, index: int, source: Draws | list[int], cls: str | None) -> Encounter:
    """One draw of encounter `index`: from `source` (a point's draws), or from the streams
    seeded by `source` (its sub-streams [*source, k]); `cls` overrides the class drawn."""

    def stream(k: int | None = None) -> Draws:
        if not isinstance(source, list):
            return source
        return np.random.default_rng(source if k is None else [*source, k])

    g = stream()
    names = [k for k, w in spec.classes.items() if w > 0]
    weights = np.array([spec.classes[k] for k in names])
    drawn = names[int(g.choice(len(names), p=weights / weights.sum()))]
    cls = drawn if cls is None else cls
    d = spec.draw
    own_speed = _u(g, d.own_speed_mps)
    tau = _u(g, d.tau_s)
    wind = _u(g, d.wind_mps)
    wind_dir = g.uniform(0, 2 * math.pi)
    psi = g.uniform(0, 2 * math.pi)
    fwd = np.array([math.cos(psi), math.sin(psi), 0.0])
    right = np.array([-fwd[1], fwd[0], 0.0])
    start = np.array([0.0, 0.0, -50.0])
    goal = start + fwd * own_speed * spec.goal_time_s
    t_meet = _u(g, spec.meet_time_s)
    # Where the own vehicle would be at t_meet flying its mission (≈1.5 s to take off).
    meet = start + fwd * own_speed * max(t_meet - 1.5, 1.0)
    r = 10.0
    params: dict[str, float] = {"own_speed_mps": own_speed, "tau_s": tau, "wind_mps": wind}
    truth: dict[str, Any] = {}
    if spec.model_mismatch:  # own stream: the encounters stay those of the same seed
        gm = stream(1)
        params["accel_scale"] = _u(gm, d.accel_scale)
        params["speed_scale"] = _u(gm, d.speed_scale)
        truth = {
            "vehicle_tau_s": tau,
            "accel_scale": params["accel_scale"],
            "speed_scale": params["speed_scale"],
            "vehicle_model": "cascade" if gm.uniform() < spec.cascade_share else "lag",
        }
    intruders: list[IntruderSpec] = []
    fault: dict[str, Any] = {}

    def add(kind: str, motion: Any, speed: float, accel: float = 0.0) -> None:
        k = len(intruders)
        rep = _report(g, d, spec.velocity_valid_share, seed=int(g.integers(1 << 30)))
        worst = {  # the encounter is as hard as its hardest intruder
            "intruder_speed_mps": speed,
            "intruder_accel_mps2": accel,
            "latency_s": rep.latency_s,
            "noise_m": rep.pos_noise_m,
            "dropout": rep.dropout,
        }
        for key, value in worst.items():
            params[key] = max(params.get(key, -math.inf), value)
        params["report_rate_hz"] = min(params.get("report_rate_hz", math.inf), rep.rate_hz)
        intruders.append(IntruderSpec(f"I{k}", kind, motion, rep, icao=0xA00000 + k + 1))

    gx = stream(3)  # miss distances: drawn only when the spec asks for them

    def passing(v: Arr, offset: Arr) -> Arr:
        """Where a straight intruder of velocity v passes relative to `meet` at t_meet: the
        drawn lateral `offset`, or with `miss_distance_m` a miss M across the relative
        velocity w (relative position offset + w (t − t_meet): its closest approach is M at
        t_meet); with `vertical_miss_m`, that far above or below."""
        if d.miss_distance_m is not None:
            miss = _u(gx, d.miss_distance_m)
            side = 1.0 if gx.uniform() < 0.5 else -1.0
            w = v - fwd * own_speed
            w_mps = math.hypot(w[0], w[1])
            across = right if w_mps < 1e-6 else np.array([-w[1], w[0], 0.0]) / w_mps
            offset = across * side * miss
            params["miss_distance_m"] = miss
        if d.vertical_miss_m is not None:
            dz = _u(gx, d.vertical_miss_m)
            offset = offset + np.array([0.0, 0.0, dz if gx.uniform() < 0.5 else -dz])
            params["vertical_miss_m"] = dz
        return offset

    def crossing_at(
        point: Arr,
        angle_deg: float,
        speed: float,
        t: float,
        vd: float = 0.0,
        offset: Arr | None = None,
    ) -> None:
        a = math.radians(angle_deg)
        v = (fwd * math.cos(a) + right * math.sin(a)) * speed + np.array([0.0, 0.0, vd])
        if offset is not None:  # the single straight intruder of its geometry
            point = point + passing(v, offset)
        add("straight", _straight(point, v, t), speed)

    geometry = (
        cls
        if cls in GEOMETRIES
        else "converging"
        if cls == "multi_source"
        else str(g.choice(["head_on", "crossing"]))
    )
    speed = _u(g, d.intruder_speed_mps)
    offset = right * g.uniform(-0.8 * r, 0.8 * r)
    if geometry == "head_on":
        crossing_at(meet, 180.0 + g.uniform(-15, 15), max(speed, 1.0), t_meet, offset=offset)
    elif geometry == "crossing":
        side = 1.0 if g.uniform() < 0.5 else -1.0
        crossing_at(meet, side * g.uniform(20, 160), max(speed, 1.0), t_meet, offset=offset)
    elif geometry == "overtaking":
        lo, hi = d.intruder_speed_mps
        if g.uniform() < 0.5 and own_speed + 2.0 <= hi:  # overtaken from behind
            speed = g.uniform(own_speed + 2.0, hi)
        else:  # we overtake a slower one
            speed = g.uniform(lo, max(lo, own_speed - 3.0))
        crossing_at(meet, g.uniform(-10, 10), speed, t_meet, offset=offset)
    elif geometry == "vertical":
        vd = (1 if g.uniform() < 0.5 else -1) * g.uniform(1.0, 4.0)
        crossing_at(meet, g.uniform(0, 360), max(speed, 1.0), t_meet, vd, offset)
    elif geometry == "converging":
        k = int(round(_u(g, d.intruders)))
        params["intruders"] = k
        for _ in range(max(k, 1)):
            s = _u(g, d.intruder_speed_mps)
            point = meet + fwd * g.uniform(-15, 15) + right * g.uniform(-8, 8)
            crossing_at(point, g.uniform(30, 330), max(s, 1.0), t_meet + g.uniform(-2, 2))
    elif geometry == "maneuvering":
        a_std = _u(g, d.intruder_accel_mps2)
        a_max = d.intruder_accel_mps2[1]
        ang = math.radians(g.uniform(30, 330))
        v0 = (fwd * math.cos(ang) + right * math.sin(ang)) * max(speed, 1.0)
        p0 = meet + offset - v0 * t_meet
        motion = RandomAccelMotion(
            _t3(p0),
            _t3(v0),
            a_std,
            a_max,
            max(d.intruder_speed_mps[1], 1.0),
            int(g.integers(1 << 30)),
        )
        add("random_accel", motion, max(speed, 1.0), a_max)
    elif geometry == "loitering":
        radius = g.uniform(15, 50)
        centre = meet + right * g.uniform(-radius, radius)
        turn = max(_u(g, d.intruder_accel_mps2), 0.05)  # centripetal: within the drawn range
        s = min(max(speed, 1.0), 8.0, math.sqrt(turn * radius))
        loiter = TurningMotion(
            _t3(centre),
            radius,
            s,
            float(g.uniform(0, 360)),
            bool(g.uniform() < 0.5),
        )
        add("turning", loiter, s, s * s / radius)
    if cls == "duplicate_icao":  # a second aircraft 150-300 m to the side, same address
        twin = dataclasses.replace(
            intruders[0],
            id="TWIN",
            motion=_straight(
                meet + right * g.uniform(150, 300) * (1 if g.uniform() < 0.5 else -1),
                fwd * -max(speed, 1.0),
                t_meet,
            ),
            motion_kind="straight",
        )
        intruders.append(twin)
    if cls == "multi_source":  # each also heard on Remote ID, with a report model of its own
        intruders[:] = [
            dataclasses.replace(
                s,
                also=(
                    (
                        "remote_id",
                        _report(g, d, spec.velocity_valid_share, int(g.integers(1 << 30))),
                    ),
                ),
            )
            for s in intruders
        ]
    if cls == "boxed_in":  # eight at once from evenly spaced bearings, no offset
        intruders.clear()
        for j in range(8):
            crossing_at(meet, j * 45.0 + 22.5, max(speed, 4.0), t_meet)
        params["intruders"] = 8
    if spec.pressure_share > 0.0:
        gp = stream(2)
        for k, one in enumerate(intruders):
            if one.also or gp.uniform() >= spec.pressure_share:
                continue
            off = _u(gp, d.altitude_offset_m) * (1.0 if gp.uniform() < 0.5 else -1.0)
            report = dataclasses.replace(
                one.report, altitude_type="pressure", altitude_offset_m=off
            )
            intruders[k] = dataclasses.replace(one, report=report)
            params["altitude_offset_m"] = max(params.get("altitude_offset_m", 0.0), abs(off))
    if cls in FAULTS:
        fault = _fault(cls, g, t_meet)
    sc = Scenario(
        name=f"{spec.name}-{index}",
        duration_s=spec.goal_time_s + 40.0,
        dt_s=0.02,
        own=OwnSpec(_t3(start), _t3(goal)),
        intruders=tuple(intruders),
        sim=SimSpec(
            wind_ned_mps=(wind * math.cos(wind_dir), wind * math.sin(wind_dir), 0.0),
            gust_accel_mps2=0.1 * wind,
            seed=int(g.integers(1 << 30)),
            **truth,
        ),
    )
    inside = spec.envelope.contains(params) and cls in GEOMETRIES
    told = None if spec.model_mismatch else tau
    return Encounter(index, cls, sc, params, inside, told, own_speed, t_meet, fault)


def _fault(cls: str, g: Draws, t_meet: float) -> dict[str, Any]:
    if cls == "adsb_burst_loss":
        t0 = t_meet - g.uniform(4, 8)
        return {"t0_s": t0, "t1_s": t0 + g.uniform(3, 6)}
    if cls == "frozen_report":
        t0 = t_meet - g.uniform(4, 8)
        return {"t0_s": t0, "t1_s": t0 + g.uniform(3, 5)}
    if cls == "position_jump":
        return {
            "t0_s": t_meet - g.uniform(2, 6),
            "jump_m": 50.0,
            "bearing_rad": g.uniform(0, 6.283),
        }
    if cls in ("own_state_loss", "link_loss"):
        t0 = t_meet - g.uniform(2, 6)
        return {"t0_s": t0, "t1_s": t0 + g.uniform(1.5, 3.0)}
    if cls == "clock_jump":
        return {"t0_s": t_meet - g.uniform(2, 6), "jump_s": float(g.choice([1.0, 2.0, 5.0]))}
    return {}


# -- methods -------------------------------------------------------------------------------
def method_config(base: CompanionConfig, method: str, enc: Encounter) -> CompanionConfig:
    """The companion configuration of one method for one encounter: its mission's cruise
    speed; its configured vehicle model unless the spec turns model mismatch off."""
    vehicle = (  # told the drawn lag, the companion needs no interval of lags
        base.vehicle
        if enc.tau_s is None
        else dataclasses.replace(base.vehicle, tau_s=enc.tau_s, tau_min_s=None, tau_max_s=None)
    )
    goal = dataclasses.replace(base.goal, cruise_mps=enc.cruise_mps)
    cfg = dataclasses.replace(base, vehicle=vehicle, goal=goal)
    if method == "nominal":  # deaf: hears no traffic source at all
        return dataclasses.replace(cfg, traffic=cfg.traffic.deaf())
    if method == "raw_cbf":
        return dataclasses.replace(
            cfg, estimator=dataclasses.replace(cfg.estimator, kind="raw", bound="none")
        )
    if method == "paper":
        return dataclasses.replace(
            cfg,
            estimator=dataclasses.replace(cfg.estimator, bound="paper"),
            barrier=dataclasses.replace(cfg.barrier, lag_model=False),
        )
    if method == "cpa_switch":
        return dataclasses.replace(
            cfg,
            daemon=dataclasses.replace(cfg.daemon, avoidance="cpa_switch"),
            estimator=dataclasses.replace(cfg.estimator, kind="raw", bound="none"),
        )
    return cfg


# -- fault injection on the simulator → companion byte stream ---------------------------------
def _msg_id(pkt: bytes) -> int:
    if len(pkt) >= 10 and pkt[0] == 0xFD:
        return pkt[7] | pkt[8] << 8 | pkt[9] << 16
    if len(pkt) >= 6 and pkt[0] == 0xFE:
        return pkt[5]
    return -1


class _Tamper:
    """`Lockstep.tamper` for one fault (see `EXPECTED`)."""

    def __init__(self, cls: str, fault: dict[str, Any]) -> None:
        self.cls = cls
        self.f = fault
        self._frozen: bytes | None = None
        self._jumped = False
        self._parser = M.MAVLink(None)
        self._parser.robust_parsing = True

    def __call__(self, t: float, pkt: bytes) -> list[bytes]:
        f = self.f
        mid = _msg_id(pkt)
        window = f.get("t0_s", math.inf) <= t < f.get("t1_s", math.inf)
        if self.cls == "adsb_burst_loss" and mid == _ADSB_ID and window:
            return []
        if self.cls == "own_state_loss" and mid == _LOCAL_POS_ID and window:
            return []
        if self.cls == "frozen_report" and mid == _ADSB_ID:
            if t < f["t0_s"]:
                self._frozen = pkt
            elif window and self._frozen is not None:
                return [self._frozen]
        if self.cls == "position_jump" and mid == _ADSB_ID and t >= f["t0_s"] and not self._jumped:
            self._jumped = True
            return [self._shift(pkt, f["jump_m"], f["bearing_rad"])]
        return [pkt]

    def _shift(self, pkt: bytes, dist_m: float, bearing: float) -> bytes:
        msg = self._parser.parse_char(pkt)
        if msg is None:
            return pkt
        frame = LocalFrame(msg.lat * 1e-7, msg.lon * 1e-7, 0.0)
        lat, lon, _ = frame.to_geodetic(dist_m * math.cos(bearing), dist_m * math.sin(bearing), 0.0)
        msg.lat, msg.lon = round(lat * 1e7), round(lon * 1e7)
        enc = M.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
        return bytes(msg.pack(enc))


# -- one run --------------------------------------------------------------------------------
def _episodes(flags: list[bool], dt: float) -> list[float]:
    out, run = [], 0
    for f in [*flags, False]:
        if f:
            run += 1
        elif run:
            out.append(run * dt)
            run = 0
    return out


# A deviation episode: the sent command at least this far from the nominal one (m/s) ...
DEVIATION_MPS = 0.5
# ... on consecutive ticks for at least this long (s)
DEVIATION_HOLD_S = 1.0
# A clear pass: flown deaf, the encounter keeps at least this many r_min of separation
CLEAR_PASS_FACTOR = 3.0


def deviation_episodes(
    t_s: list[float], deviating: list[bool], dt_s: float
) -> tuple[int, float | None]:
    """Episodes of ticks deviating (`deviating[k]` at tick time `t_s[k]`) held for at least
    `DEVIATION_HOLD_S`, and the time the first of them began (None: none)."""
    count, first_t_s, run = 0, None, 0
    for k, dev in enumerate([*deviating, False]):
        if dev:
            run += 1
            continue
        if run and run * dt_s >= DEVIATION_HOLD_S - 1e-9:
            count += 1
            if first_t_s is None:
                first_t_s = t_s[k - run]
        run = 0
    return count, first_t_s


def run_method(
    enc: Encounter, base: CompanionConfig, method: str, out: Path | None = None
) -> dict[str, Any]:
    """Fly `enc` with `method`; the metrics row. `out` records logs (a replay)."""
    cfg = method_config(base, method, enc)
    cls, f = enc.cls, (enc.fault if method != "nominal" else {})
    t0, t1 = f.get("t0_s", math.inf), f.get("t1_s", math.inf)

    def link(t: float) -> LinkFaults:
        return LinkFaults(True, True) if t0 <= t < t1 else LinkFaults()

    def clock(t: float) -> float:
        return t + f["jump_s"] if t >= t0 else t

    tampered = ("adsb_burst_loss", "own_state_loss", "frozen_report", "position_jump")
    tamper = _Tamper(cls, f) if cls in tampered and f else None
    ls = Lockstep(
        enc.scenario,
        cfg,
        out or Path("."),
        faults=link if cls == "link_loss" and f else None,
        record=out is not None,
        tamper=tamper,
        clock=clock if cls == "clock_jump" and f else None,
    )
    ids = {ident: j for j, s in enumerate(enc.scenario.intruders) for ident in s.track_ids}
    rb = cfg.barrier
    r_min = rb.r_h_m
    lim = cfg.vehicle
    goal = [float(x) for x in enc.scenario.own.goal_ned_m]
    dt = ls.dt
    n_steps = math.ceil(enc.scenario.duration_s / dt)
    sep_min = math.inf
    sep_min_t_s: float | None = None
    viol_ticks = 0
    path_m = 0.0
    t_goal: float | None = None
    prev = [float(x) for x in enc.scenario.own.start_ned_m]
    intervening: list[bool] = []
    tick_t_s: list[float] = []
    deviating: list[bool] = []
    qp = Counter[str]()
    actions = Counter[str]()
    # softened ticks at which every neighbor's certificate held (each h ≥ 0): the rows were
    # infeasible inside the theorem's h ≥ 0, so (A4) or (A3) failed there; the others are
    # recoveries (a track born inside its candidates, a report that moved the estimate in)
    certified_softened = 0
    covered = checked = merged_ticks = mixed_ticks = 0
    bad_setpoints = 0
    stale_setpoints = 0
    commanding_ticks = 0
    resume_s: float | None = None
    fault_end = (
        f.get("t1_s", f.get("t0_s"))
        if cls in ("own_state_loss", "link_loss", "clock_jump")
        else None
    )
    timeout = cfg.daemon.own_state_timeout_s
    for _ in range(n_steps):
        ls.step()
        t = ls.sim.t_s
        rec = ls.last_record
        assert rec is not None
        own_arr = ls.sim.vehicle.state.p_ned_m
        own = own_arr.tolist()
        if ls.sim.neighbors:
            nb_p = np.stack([nb.motion.p_ned_m for nb in ls.sim.neighbors])
            sep = float(np.min(q_distance(own_arr - nb_p, rb)))
            if sep < sep_min:
                sep_min, sep_min_t_s = sep, t
            viol_ticks += sep < r_min
        if t_goal is None:
            path_m += math.dist(own, prev)
            if math.dist(own, goal) < cfg.goal.arrive_radius_m:
                t_goal = t
        prev = own
        act = rec["action"]
        actions[act] += 1
        if act == "softened" and rec["neighbors"]:
            certified_softened += all(
                nb["h"] is not None and nb["h"] >= 0.0 for nb in rec["neighbors"]
            )
        qp[rec["qp_status"]] += 1
        intervening.append(act not in ("pass", "none"))
        u_nom, u_cmd = rec["u_nom_ned_mps"], rec["u_cmd_ned_mps"]
        tick_t_s.append(t)
        deviating.append(
            u_nom is not None and u_cmd is not None and math.dist(u_cmd, u_nom) >= DEVIATION_MPS
        )
        if rec["commanding"]:
            commanding_ticks += 1
            u = rec["u_cmd_ned_mps"]
            ok = (
                u is not None
                and all(math.isfinite(x) for x in u)
                and math.hypot(u[0], u[1]) <= lim.speed_hor_max_mps + 1e-6
                and abs(u[2]) <= lim.speed_vert_max_mps + 1e-6
            )
            bad_setpoints += not ok
            own_state = ls.core.own
            if own_state is None or ls.clock(t) - own_state.t_s > timeout + 1e-9:
                stale_setpoints += 1
            if fault_end is not None and resume_s is None and t >= fault_end:
                resume_s = t - fault_end
        for nb in rec["neighbors"]:
            if len(nb["heard_as"]) > 1:
                merged_ticks += 1
                mixed_ticks += len({ids.get(i, -1) for i in nb["heard_as"]}) > 1
            j = ids.get(nb["id"])
            if j is None or j >= len(ls.sim.neighbors):
                continue
            err = math.dist(nb["p_est_ned_m"], ls.sim.neighbors[j].motion.p_ned_m.tolist())
            checked += 1
            covered += err <= nb["bound_m"] + 1e-9
        if t_goal is not None and t > t_goal + 2.0 and t > enc.meet_time_s + 8.0:
            break
    summary = ls.finish()
    episodes = _episodes(intervening, dt)
    n_deviations, first_deviation_t_s = deviation_episodes(tick_t_s, deviating, dt)
    row: dict[str, Any] = {
        "index": enc.index,
        "class": enc.cls,
        "method": method,
        "in_envelope": enc.in_envelope,
        "intruders": len(enc.scenario.intruders),
        "r_min_m": r_min,
        "min_sep_m": sep_min,
        "min_sep_ratio": sep_min / r_min if math.isfinite(sep_min) else math.inf,
        "min_sep_t_s": sep_min_t_s,  # when this run's minimum separation was (s)
        "violation_s": viol_ticks * dt,
        "goal_reached": t_goal is not None,
        "time_to_goal_s": t_goal,
        "path_m": path_m,
        "interventions": len(episodes),
        "intervention_max_s": max(episodes, default=0.0),
        "intervention_total_s": sum(episodes),
        # ‖u_cmd − u_nom‖ ≥ DEVIATION_MPS held ≥ DEVIATION_HOLD_S: how often, first from (s)
        "deviation_episodes": n_deviations,
        "first_deviation_t_s": first_deviation_t_s,
        "bound_coverage": covered / checked if checked else None,
        # (track, tick) pairs of tracks fusing several identities, and of those fusing the
        # identities of two different aircraft (never expected)
        "merged_track_ticks": merged_ticks,
        "mixed_track_ticks": mixed_ticks,
        "qp_status": dict(qp),
        "actions": dict(actions),
        "softened_ticks": actions.get("softened", 0),
        "softened_certified_ticks": certified_softened,
        "commanding_ticks": commanding_ticks,
        "bad_setpoints": bad_setpoints,
        "stale_setpoints": stale_setpoints,
        "resume_after_fault_s": resume_s,
    }
    row["expected_held"] = _expected_held(enc, row) if enc.cls in FAULTS else None
    if summary:
        row["logs"] = summary["logs"]
    return row


def _expected_held(enc: Encounter, row: dict[str, Any]) -> bool:
    cls = enc.cls
    if row["bad_setpoints"]:
        return False
    if cls in ("adsb_burst_loss", "frozen_report", "position_jump", "duplicate_icao"):
        return bool(row["violation_s"] == 0.0)
    if cls == "multi_source":
        return bool(row["violation_s"] == 0.0 and row["mixed_track_ticks"] == 0)
    if cls in ("own_state_loss", "link_loss"):
        r = row["resume_after_fault_s"]
        return row["stale_setpoints"] == 0 and r is not None and r <= 1.0
    if cls == "boxed_in":
        return bool(row["actions"].get("softened", 0) + row["actions"].get("brake", 0) > 0)
    if cls == "clock_jump":
        r = row["resume_after_fault_s"]
        return r is not None and r <= 2.0
    return True


def run_encounter(
    spec: CampaignSpec, base: CompanionConfig, index: int, out: Path | None = None
) -> list[dict[str, Any]]:
    """Every method on encounter `index`, with overheads against its nominal run."""
    enc = generate(spec, index, cfg=base)
    nominal = run_method(enc, base, "nominal", out / "nominal" if out else None)
    rows = []
    for method in spec.methods:
        row = run_method(enc, base, method, out / method if out else None)
        row["params"] = enc.params
        row["rejected_draws"] = dict(enc.rejected_draws)
        row["conflict"] = nominal["min_sep_m"] < nominal["r_min_m"]
        row["nominal_min_sep_m"] = nominal["min_sep_m"]
        # every intruder's reports carry a velocity (a track born without one starts with a
        # wide, fast-growing bound: the nuisance figure is split by it)
        row["velocity_reported"] = all(i.report.velocity_valid for i in enc.scenario.intruders)
        # when the unmitigated flight came closest, and how long before it we deviated
        t_cpa, t_dev = nominal["min_sep_t_s"], row["first_deviation_t_s"]
        row["nominal_cpa_t_s"] = t_cpa
        row["lead_time_s"] = t_cpa - t_dev if t_cpa is not None and t_dev is not None else None
        t0, t1 = nominal["time_to_goal_s"], row["time_to_goal_s"]
        row["time_overhead_s"] = t1 - t0 if t0 is not None and t1 is not None else None
        row["path_overhead"] = (
            row["path_m"] / nominal["path_m"] - 1.0
            if row["goal_reached"] and nominal["goal_reached"]
            else None
        )
        rows.append(row)
    return rows


# -- a whole campaign ----------------------------------------------------------------------
def quiet_worker_logs() -> None:
    """In a worker process: only errors from the companion (thousands of flights)."""
    logging.getLogger("companion").setLevel(logging.ERROR)


def _worker(args: tuple[CampaignSpec, CompanionConfig, int]) -> list[dict[str, Any]]:
    spec, base, index = args
    quiet_worker_logs()
    return run_encounter(spec, base, index)


def _local(
    spec: CampaignSpec, base: CompanionConfig, indices: list[int], workers: int
) -> Iterator[list[dict[str, Any]]]:
    if workers <= 1:
        for i in indices:
            yield _worker((spec, base, i))
        return
    import multiprocessing as mp

    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_worker, (spec, base, i)) for i in indices]
        for fut in as_completed(futures):
            yield fut.result()


def _ray(
    spec: CampaignSpec, base: CompanionConfig, indices: list[int], address: str
) -> Iterator[list[dict[str, Any]]]:
    """The same encounters as Ray tasks; `address` "local" starts a private local instance."""
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("--backend ray needs the 'ray' package (pip install 'ray')") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(
            address=None if address == "local" else address,
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=False,
        )
    try:
        task = ray.remote(_worker)
        pending = [task.remote((spec, base, i)) for i in indices]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


def run_campaign(
    spec: CampaignSpec,
    base: CompanionConfig,
    workers: int = os.cpu_count() or 1,
    backend: Literal["local", "ray"] = "local",
    address: str = "local",
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Every encounter of `spec` by every method; rows sorted by (index, method order)."""
    indices = list(range(spec.encounters))
    source = (
        _ray(spec, base, indices, address)
        if backend == "ray"
        else _local(spec, base, indices, workers)
    )
    rows: list[dict[str, Any]] = []
    for k, encounter_rows in enumerate(source, 1):
        rows += encounter_rows
        if progress is not None:
            progress(k, len(indices))
    order = {m: j for j, m in enumerate(spec.methods)}
    rows.sort(key=lambda r: (r["index"], order[r["method"]]))
    return rows


def _q(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


# Near mid-air collision for small UAS: half the protection radius (5 m at r_min = 10 m), in
# the barrier's Q-distance (so half the vertical radius too). Chosen here, not a standard.
NMAC_FRACTION = 0.5


def _field_metrics(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """Risk ratios (loss of separation, NMAC) against the same encounters flown deaf, with
    their 95 % intervals (tools.risk); the nuisance rate: the share of clear passes (flown
    deaf, ≥ CLEAR_PASS_FACTOR r_min apart) with a deviation episode, with its 95 %
    Clopper-Pearson interval; the share of non-conflicts with any intervention; the lead
    time (the unmitigated closest approach's time less the first deviation's, over the
    encounters with one); interventions per conflict and the share of encounters needing
    the fallback (a softened or braking tick)."""
    n = len(rs)
    conflicts = [r for r in rs if r["conflict"]]
    clear = [r for r in rs if not r["conflict"]]
    passes = [r for r in rs if r["nominal_min_sep_m"] >= CLEAR_PASS_FACTOR * r["r_min_m"]]
    nuisances = sum(r["deviation_episodes"] > 0 for r in passes)
    with_v = [r for r in passes if r.get("velocity_reported", True)]
    nuisances_v = sum(r["deviation_episodes"] > 0 for r in with_v)
    leads = [r["lead_time_s"] for r in rs if r["lead_time_s"] is not None]
    nmac_none = sum(r["nominal_min_sep_m"] < NMAC_FRACTION * r["r_min_m"] for r in rs)
    nmac = sum(r["min_sep_m"] < NMAC_FRACTION * r["r_min_m"] for r in rs)
    los = risk_ratio(sum(r["violation_s"] > 0 for r in rs), len(conflicts), n)
    near = risk_ratio(nmac, nmac_none, n)

    def fallback(r: dict[str, Any]) -> bool:
        return bool(r["actions"].get("softened", 0) + r["actions"].get("brake", 0) > 0)

    def soft(r: dict[str, Any]) -> int:
        return int(r["actions"].get("softened", 0))

    def certified(r: dict[str, Any]) -> int:  # softened with every neighbor's h ≥ 0
        return int(r.get("softened_certified_ticks", 0))

    def having(rows: list[dict[str, Any]], ticks: Callable[[dict[str, Any]], int]) -> int:
        """How many of `rows` have a tick of the kind `ticks` counts."""
        return sum(ticks(r) > 0 for r in rows)

    # One intruder drawn slower than our cruise (a manoeuvring or loitering one may fly
    # faster): issue 36 asks for no softened tick there at any report link inside the
    # envelope.
    slow = [
        r
        for r in rs
        if r.get("intruders") == 1
        and r.get("params", {}).get("intruder_speed_mps", math.inf)
        < r.get("params", {}).get("own_speed_mps", 0.0)
    ]
    # ... of those, the ones whose simulated vehicle is no weaker than configured (its
    # acceleration and speed limits at least the companion's: outside that, A3 is broken).
    strong = [
        r
        for r in slow
        if r["params"].get("accel_scale", 1.0) >= 1.0 and r["params"].get("speed_scale", 1.0) >= 1.0
    ]

    return {
        "risk_ratio": los.ratio,
        "risk_ratio_ci": [los.lo, los.hi],
        "nmac": nmac,
        "nmac_unmitigated": nmac_none,
        "nmac_risk_ratio": near.ratio,
        "nmac_risk_ratio_ci": [near.lo, near.hi],
        "non_conflicts": len(clear),
        "clear_passes": len(passes),
        "nuisance_rate": nuisances / len(passes) if passes else None,
        "nuisance_rate_ci": list(clopper_pearson(nuisances, len(passes))) if passes else None,
        # the same over the clear passes whose reports carry a velocity
        "clear_passes_with_velocity": len(with_v),
        "nuisance_rate_with_velocity": nuisances_v / len(with_v) if with_v else None,
        "nuisance_rate_with_velocity_ci": list(clopper_pearson(nuisances_v, len(with_v)))
        if with_v
        else None,
        # the "nuisance_rate" before issue 36: any intervention (a tick not "pass") at all
        "intervened_non_conflicts_rate": sum(r["interventions"] > 0 for r in clear) / len(clear)
        if clear
        else None,
        "lead_time_p50_s": _q(leads, 50),
        "lead_time_p95_s": _q(leads, 95),
        "interventions_per_conflict": sum(r["interventions"] for r in conflicts) / len(conflicts)
        if conflicts
        else None,
        "intervention_s_per_conflict": sum(r["intervention_total_s"] for r in conflicts)
        / len(conflicts)
        if conflicts
        else None,
        "fallback_share": sum(fallback(r) for r in rs) / n,
        "slow_single_encounters": len(slow),
        "slow_single_softened": having(slow, soft),
        "slow_single_softened_ticks": sum(map(soft, slow)),
        "slow_single_strong_encounters": len(strong),
        "slow_single_strong_softened": having(strong, soft),
        # ... with the certificate holding at that tick (h ≥ 0): inside the theorem
        "slow_single_certified_softened": having(slow, certified),
        "slow_single_certified_softened_ticks": sum(map(certified, slow)),
        "slow_single_strong_certified_softened": having(strong, certified),
    }


def aggregate(rows: list[dict[str, Any]], methods: tuple[str, ...]) -> dict[str, Any]:
    """Per-method figures over the in-envelope geometry encounters, and the fault table."""
    table = {}
    for m in methods:
        rs = [r for r in rows if r["method"] == m and r["in_envelope"]]
        if not rs:
            continue
        ratios = [r["min_sep_ratio"] for r in rs if math.isfinite(r["min_sep_ratio"])]
        t_over = [r["time_overhead_s"] for r in rs if r["time_overhead_s"] is not None]
        p_over = [r["path_overhead"] for r in rs if r["path_overhead"] is not None]
        cov = [r["bound_coverage"] for r in rs if r["bound_coverage"] is not None]
        status = Counter[str]()
        for r in rs:
            status.update(r["qp_status"])
        table[m] = {
            "encounters": len(rs),
            "conflicts": sum(r["conflict"] for r in rs),
            "violations": sum(r["violation_s"] > 0 for r in rs),
            "violation_rate": sum(r["violation_s"] > 0 for r in rs) / len(rs),
            "violation_s_total": sum(r["violation_s"] for r in rs),
            "goal_rate": sum(r["goal_reached"] for r in rs) / len(rs),
            "min_sep_ratio_min": min(ratios, default=None),
            "min_sep_ratio_p1": _q(ratios, 1),
            "min_sep_ratio_p50": _q(ratios, 50),
            "time_overhead_p50_s": _q(t_over, 50),
            "time_overhead_p95_s": _q(t_over, 95),
            "path_overhead_p50": _q(p_over, 50),
            "path_overhead_p95": _q(p_over, 95),
            "interventions_mean": float(np.mean([r["interventions"] for r in rs])),
            "bound_coverage_mean": float(np.mean(cov)) if cov else None,
            "bound_coverage_min": min(cov, default=None),
            "bad_setpoints": sum(r["bad_setpoints"] for r in rs),
            "qp_status": dict(status),
        } | _field_metrics(rs)
    faults = {}
    for cls in FAULTS:
        rs = [
            r
            for r in rows
            if r["class"] == cls and r["method"] == (methods[0] if methods else "ours")
        ]
        if rs:
            faults[cls] = {
                "expected": EXPECTED[cls],
                "encounters": len(rs),
                "held": sum(bool(r["expected_held"]) for r in rs),
                "violations": sum(r["violation_s"] > 0 for r in rs),
                "bad_setpoints": sum(r["bad_setpoints"] for r in rs),
                "stale_setpoints": sum(r["stale_setpoints"] for r in rs),
                "with_merged_tracks": sum(r["merged_track_ticks"] > 0 for r in rs),
                "mixed_track_ticks": sum(r["mixed_track_ticks"] for r in rs),
            }
    outside = [r for r in rows if not r["in_envelope"] and r["class"] in GEOMETRIES]
    return {
        "methods": table,
        "faults": faults,
        "outside_envelope": {
            m: {
                "encounters": sum(r["method"] == m for r in outside),
                "violations": sum(r["method"] == m and r["violation_s"] > 0 for r in outside),
            }
            for m in methods
        },
    }


CSV_COLUMNS = (
    "index", "class", "method", "in_envelope", "conflict", "intruders", "min_sep_m",
    "min_sep_ratio", "nominal_min_sep_m", "violation_s", "goal_reached", "time_to_goal_s",
    "time_overhead_s", "path_overhead", "interventions", "intervention_max_s",
    "deviation_episodes", "lead_time_s", "velocity_reported",
    "bound_coverage", "bad_setpoints", "stale_setpoints", "resume_after_fault_s",
    "merged_track_ticks", "mixed_track_ticks", "expected_held", "softened_ticks",
    "softened_certified_ticks",
)  # fmt: skip


def rejected_draws(rows: list[dict[str, Any]], method: str) -> dict[str, int]:
    """Draws refused over the campaign, by reason (each encounter counted once: `method`'s
    rows)."""
    total = Counter[str]()
    for r in rows:
        if r["method"] == method:
            total.update(r.get("rejected_draws", {}))
    return dict(sorted(total.items()))


def write_outputs(
    out: Path,
    spec: CampaignSpec,
    rows: list[dict[str, Any]],
    elapsed_s: float,
    command: str,
    code: str | None = None,
) -> dict[str, Any]:
    """campaign.json (spec, aggregates, machine, code revision, command), encounters.csv,
    index.html. `code`: the revision the campaign started from (default: read now)."""
    out.mkdir(parents=True, exist_ok=True)
    agg = aggregate(rows, spec.methods)
    ours = [r for r in rows if r["method"] == spec.methods[0]]
    worst = sorted(ours, key=lambda r: r["min_sep_ratio"])[:10]
    doc = {
        "spec": dataclasses.asdict(spec),
        **provenance(command, code),
        "elapsed_s": elapsed_s,
        "encounters": spec.encounters,
        # draws refused before each encounter's (tools.campaign.generate), by reason
        "rejected_draws": rejected_draws(rows, spec.methods[0] if spec.methods else "ours"),
        "aggregate": agg,
        "worst": [
            {k: r[k] for k in ("index", "class", "min_sep_m", "min_sep_ratio", "violation_s")}
            for r in worst
        ],
    }
    (out / "campaign.json").write_text(json.dumps(json_safe(doc), indent=2) + "\n")
    with (out / "encounters.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow(["" if r.get(c) is None else r.get(c) for c in CSV_COLUMNS])
    from .campaign_report import write_html

    write_html(out, doc, rows)
    return doc


def provenance(command: str, code: str | None = None) -> dict[str, str]:
    """Where a figure comes from: date, machine, the command that printed it and the code
    revision (`code`, else read now); `companion results` prints them beside the figures."""
    return {
        "date": time.strftime("%Y-%m-%d"),
        "machine": (
            f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
        ),
        "command": command,
        "code": code or revision(),
    }


def revision() -> str:
    """The git commit the campaign ran (with '+changes' when the tree was dirty)."""
    import subprocess

    here = Path(__file__).parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return "unknown"
    return (head or "unknown") + ("+changes" if dirty else "")
