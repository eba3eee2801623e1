"""Typed, validated configuration.

Every section is a frozen dataclass whose fields carry their allowed range in the field
metadata. `load_section` builds one from a plain mapping (parsed TOML): unknown keys, wrong
types and out-of-range values raise `ConfigError` naming the dotted key.
"""

from __future__ import annotations

import math
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

from companion.errors import ConfigError
from companion.sources import SOURCES

T = TypeVar("T")

REDACTED = "<redacted>"
MQTT_PASSWORD_ENV = "COMPANION_MQTT_PASSWORD"  # `companion run` reads the password from here
# Values never written anywhere (logs, records, configurations the tools write, messages).
SECRET_KEYS = ("mqtt.password",)
_ADSB_EMITTER_UAV = 14  # ADSB_EMITTER_TYPE_UAV
_REFUSED_KEYS = {
    "link.signing_key": "a signing key is never put in the configuration, where logs and "
    "copies would carry it; put it in a file and set link.signing_key_file",
    "vehicle.hold_s": "the command's hold is the tick period: set daemon.tick_hz",
}


def rng(
    lo: float | None = None, hi: float | None = None, *, open_lo: bool = False
) -> dict[str, Any]:
    """Field metadata: inclusive range [lo, hi] (lo exclusive with `open_lo`)."""
    return {"lo": lo, "hi": hi, "open_lo": open_lo}


def _range_text(meta: Mapping[str, Any]) -> str:
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta.get("open_lo") else "["
    return f"{left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"


def _check_range(key: str, value: float, meta: Mapping[str, Any]) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    bad = (
        not math.isfinite(value)
        or (lo is not None and (value <= lo if meta.get("open_lo") else value < lo))
        or (hi is not None and value > hi)
    )
    if bad:
        raise ConfigError(f"{key} = {value!r} is out of range; allowed {_range_text(meta)}")


def _convert(key: str, tp: Any, value: Any, meta: Mapping[str, Any]) -> Any:
    origin = get_origin(tp)
    if is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} must be a table, got {type(value).__name__}")
        return load_section(tp, value, prefix=key)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"{key} = {value!r} is not one of {list(choices)}")
        return value
    if origin in (types.UnionType, typing.Union):
        members = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(key, members[0], value, meta)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key} must be an array, got {type(value).__name__}")
        items: tuple[Any, ...] = tuple(value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", args[0], v, meta) for i, v in enumerate(items))
        if len(items) != len(args):
            raise ConfigError(f"{key} must have {len(args)} elements, got {len(items)}")
        return tuple(
            _convert(f"{key}[{i}]", a, v, meta)
            for i, (a, v) in enumerate(zip(args, items, strict=True))
        )
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        _check_range(key, float(value), meta)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        _check_range(key, float(value), meta)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported field type {tp!r}")  # pragma: no cover


def load_section(cls: type[T], data: Mapping[str, Any], prefix: str = "") -> T:
    """Build dataclass `cls` from `data`, rejecting unknown keys by their dotted name."""
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in fields(cls) if not f.metadata.get("derived")}  # type: ignore[arg-type]
    for key in data:
        if key not in known:
            dotted = f"{prefix}.{key}" if prefix else key
            if dotted in _REFUSED_KEYS:
                raise ConfigError(f"{dotted}: {_REFUSED_KEYS[dotted]}")
            raise ConfigError(f"unknown key {dotted!r}; known keys: {sorted(known)}")
    kwargs: dict[str, Any] = {}
    for name, f in known.items():
        dotted = f"{prefix}.{name}" if prefix else name
        if name in data and dotted in SECRET_KEYS:
            try:
                kwargs[name] = _convert(dotted, hints[name], data[name], f.metadata)
            except ConfigError as exc:  # the message names the key, never the secret
                raise ConfigError(str(exc).replace(repr(data[name]), REDACTED)) from None
        elif name in data:
            kwargs[name] = _convert(dotted, hints[name], data[name], f.metadata)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise ConfigError(f"missing required key {dotted!r}")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix or cls.__name__}: {exc}") from exc


def read_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file, translating I/O and syntax errors into `ConfigError`."""
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc


@dataclass(frozen=True)
class VehicleConfig:
    """The companion's model of its own vehicle (PX4 velocity loop as a first-order lag).

    `tau_s` is the velocity-loop time constant; horizontal limits are norms (as PX4's
    MPC_XY_VEL_MAX / MPC_ACC_HOR), vertical limits are absolute values. The certificate
    covers a true time constant anywhere in [`tau_min_s`, `tau_max_s`] (None: `tau_s`;
    docs/design.md §4.5, A3): its rows and limit rows take the slowest (`tau_slow_s`), or
    the fastest where that asks more; the standoff plans with `tau_s`. `hold_s` is how
    long each command is held before the next (not a key: the tick period, which
    `CompanionConfig.filter` sets from `daemon.tick_hz`; 0: the continuous-time
    certificate).
    """

    tau_s: float = field(default=0.3, metadata=rng(0.0, 2.0, open_lo=True))
    tau_min_s: float | None = field(default=None, metadata=rng(0.0, 2.0, open_lo=True))
    tau_max_s: float | None = field(default=None, metadata=rng(0.0, 2.0, open_lo=True))
    speed_hor_max_mps: float = field(default=12.0, metadata=rng(0.0, 50.0, open_lo=True))
    speed_vert_max_mps: float = field(default=3.0, metadata=rng(0.0, 20.0, open_lo=True))
    accel_hor_max_mps2: float = field(default=5.0, metadata=rng(0.0, 30.0, open_lo=True))
    accel_vert_max_mps2: float = field(default=3.0, metadata=rng(0.0, 30.0, open_lo=True))
    hold_s: float = field(default=0.0, metadata={"derived": True})

    def __post_init__(self) -> None:
        if not self.tau_lo_s <= self.tau_s <= self.tau_hi_s:
            raise ConfigError(
                f"vehicle.tau_min_s ({self.tau_lo_s}) ≤ vehicle.tau_s ({self.tau_s}) ≤ "
                f"vehicle.tau_max_s ({self.tau_hi_s}) does not hold"
            )
        if not 0.0 <= self.hold_s <= self.tau_lo_s:
            raise ConfigError(
                f"the tick period ({self.hold_s:.3g} s = 1 / daemon.tick_hz) must not exceed "
                f"the fastest velocity-loop time constant, vehicle.tau_min_s (or tau_s) "
                f"({self.tau_lo_s} s): the sampled-data certificate needs it"
            )

    @property
    def tau_lo_s(self) -> float:
        """The fastest velocity-loop time constant the certificate covers."""
        return self.tau_s if self.tau_min_s is None else self.tau_min_s

    @property
    def tau_hi_s(self) -> float:
        """The slowest velocity-loop time constant the certificate covers."""
        return self.tau_s if self.tau_max_s is None else self.tau_max_s

    @property
    def tau_slow_s(self) -> float:
        """The slowest lag the rows, the limit rows and every check of a command plan for:
        τ_hi·e^(T/τ_hi) for a command held T = `hold_s`. While v nears the held u the
        lag's acceleration decays as e^(−s/τ'), and by the hold's end a vehicle of any τ'
        in the interval answers at least as a lag of τ_hi·e^(T/τ_hi) does at once
        (docs/design.md §4.5, "Sampled data"); τ_hi itself at T = 0."""
        hi = self.tau_hi_s
        return hi if self.hold_s == 0.0 else hi * math.exp(self.hold_s / hi)

    def at_slowest(self) -> VehicleConfig:
        """This vehicle as one lag, the slowest the rows plan for (`tau_slow_s`): the model
        every check of a command's response takes."""
        slow = self.tau_slow_s
        if slow == self.tau_s:
            return self
        return replace(self, tau_s=slow, tau_min_s=None, tau_max_s=None, hold_s=0.0)


@dataclass(frozen=True)
class BarrierConfig:
    """AI-CBF shape and robustness margins (docs/design.md §4.4-4.5).

    `form = "distance"`: h = ‖p − p̂‖_Q − (r_h + b) − braking term; `"paper"`: the paper's
    h = ‖p − p̂‖²_Q − b − r_h, kept for comparison (no lag model).
    """

    form: Literal["distance", "paper"] = "distance"
    r_h_m: float = field(default=10.0, metadata=rng(0.0, 10_000.0, open_lo=True))
    r_v_m: float = field(default=10.0, metadata=rng(0.0, 10_000.0, open_lo=True))
    alpha_per_s: float = field(default=1.0, metadata=rng(0.0, 100.0, open_lo=True))
    # Below zero the rows ask ḣ ≥ −recovery_per_s·h instead (an extended class-K function
    # with two slopes): how fast a violation is recovered, apart from how late the rows act.
    recovery_per_s: float = field(default=1.0, metadata=rng(0.0, 100.0, open_lo=True))
    lag_model: bool = True
    # A dead time before the vehicle answers a command (lag model): it flies on at its
    # velocity this long before the lag and the braking start, so β gains δ·c₊. In shield
    # mode at least daemon.takeover_delay_s (the mode switch of a takeover).
    reaction_delay_s: float = field(default=0.0, metadata=rng(0.0, 10.0))
    brake_accel_mps2: float = field(default=2.0, metadata=rng(0.0, 30.0, open_lo=True))
    # The planned deceleration of the horizontal-separation candidate (core.barrier): its
    # normal is horizontal, so only the horizontal limit bounds it (A5: this +
    # neighbor_accel_max ≤ vehicle.accel_hor_max cos 22.5°). None: brake_accel_mps2.
    brake_accel_hor_mps2: float | None = field(default=None, metadata=rng(0.0, 30.0, open_lo=True))
    # Crowds (core.barrier `barrier_rows`): with two or more neighbors whose h is below
    # crowded_h_m, each row plans this smaller deceleration wherever it still certifies
    # (h ≥ 0 at it): their escapes compete for one acceleration, and acting earlier keeps
    # them jointly feasible. None: no crowd rule.
    brake_accel_hor_crowded_mps2: float | None = field(
        default=None, metadata=rng(0.0, 30.0, open_lo=True)
    )
    crowded_h_m: float = field(default=100.0, metadata=rng(0.0, 1e5))
    neighbor_accel_max_mps2: float = field(default=0.5, metadata=rng(0.0, 30.0))
    # Sideways escape (core.barrier): this many fixed horizontal directions, evenly spaced
    # from north, each a half-plane candidate beside the line-of-sight ones; 0: none (the
    # certificate credits braking along the line of sight only).
    escape_directions: int = field(default=0, metadata=rng(0, 64))
    velocity_error_mps: float = field(default=0.5, metadata=rng(0.0, 50.0))
    max_neighbors: int = field(default=200, metadata=rng(1, 5000))
    # The floor: a barrier keeps the vehicle this far above the local origin (m, up
    # positive); None: no floor (filter mode programs that land through the companion).
    floor_alt_m: float | None = field(default=None, metadata=rng(-1e4, 1e5))

    def __post_init__(self) -> None:
        if self.form == "paper" and self.lag_model:
            raise ConfigError("barrier.lag_model = true needs barrier.form = 'distance'")
        crowded = self.brake_accel_hor_crowded_mps2
        if crowded is not None and crowded > self.brake_hor_mps2:
            raise ConfigError(
                f"barrier.brake_accel_hor_crowded_mps2 ({crowded}) must not exceed the "
                f"horizontal planned deceleration ({self.brake_hor_mps2}: "
                "barrier.brake_accel_hor_mps2, else barrier.brake_accel_mps2): in a crowd the "
                "rows plan the smaller one"
            )

    @property
    def brake_hor_mps2(self) -> float:
        """a_b of the horizontal-separation candidate."""
        hor = self.brake_accel_hor_mps2
        return self.brake_accel_mps2 if hor is None else hor

    @property
    def bound_scale(self) -> float:
        """s = max(1, r_h/r_v): a Euclidean length b is at most s·b in Q-distance."""
        return max(1.0, self.r_h_m / self.r_v_m)


@dataclass(frozen=True)
class QpConfig:
    """Safety-filter QP (docs/design.md §4.7): backend, CLF rate c and slack weight p."""

    backend: Literal["piqp", "daqp"] = "piqp"
    clf_rate_per_s: float = field(default=0.1, metadata=rng(0.0, 100.0))
    slack_weight: float = field(default=0.5, metadata=rng(0.0, 1e9, open_lo=True))
    max_iter: int = field(default=60, metadata=rng(5, 10_000))
    soft_violation_weight: float = field(default=1e4, metadata=rng(0.0, 1e12, open_lo=True))


@dataclass(frozen=True)
class GoalConfig:
    """Nominal command in `goal` mode: fly to a destination at a cruise speed."""

    cruise_mps: float = field(default=8.0, metadata=rng(0.0, 50.0, open_lo=True))
    gain_per_s: float = field(default=1.0, metadata=rng(0.0, 100.0, open_lo=True))
    arrive_radius_m: float = field(default=1.0, metadata=rng(0.0, 10_000.0, open_lo=True))


@dataclass(frozen=True)
class FilterConfig:
    """Everything the pure safety filter needs."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    qp: QpConfig = field(default_factory=QpConfig)
    goal: GoalConfig = field(default_factory=GoalConfig)

    @property
    def hold_loss_share(self) -> float:
        """κ: the largest share of h ≥ 0 that a row met at a tick can lose before the next
        under a held command, κ = αT (1 + T (1 + D/a_b)/(2 τ_p)) with T = `vehicle.hold_s`,
        τ_p = τ + δ, a_b the smallest planned deceleration and D = s·a_max + ‖(A_h, A_v)‖
        the fastest the closing speed grows (docs/design.md §4.5, "Sampled data"; A6: κ ≤ 1).
        0 in continuous time."""
        veh, bar = self.vehicle, self.barrier
        hold = veh.hold_s
        if hold == 0.0 or not bar.lag_model:
            return 0.0
        a_b = min(
            bar.brake_accel_mps2, bar.brake_hor_mps2, bar.brake_accel_hor_crowded_mps2 or math.inf
        )
        grow = bar.bound_scale * bar.neighbor_accel_max_mps2 + math.hypot(
            veh.accel_hor_max_mps2, veh.accel_vert_max_mps2
        )
        tau_p = veh.tau_s + bar.reaction_delay_s
        return bar.alpha_per_s * hold * (1.0 + hold * (1.0 + grow / a_b) / (2.0 * tau_p))

    @property
    def deliverable_accel_mps2(self) -> float:
        """A_min: the acceleration the filter's limit rows deliver along any barrier normal,
        min(A_h cos 22.5°, A_v r_h/r_v) (companion.core.barrier, assumption A5)."""
        veh, bar = self.vehicle, self.barrier
        return min(
            veh.accel_hor_max_mps2 * math.cos(math.pi / 8),
            veh.accel_vert_max_mps2 * bar.r_h_m / bar.r_v_m,
        )

    def __post_init__(self) -> None:
        bar = self.barrier
        if not bar.lag_model:
            return
        need = bar.brake_accel_mps2 + bar.bound_scale * bar.neighbor_accel_max_mps2
        have = self.deliverable_accel_mps2
        if need > have + 1e-9:
            raise ConfigError(
                "the barrier is not a valid CBF with this configuration: "
                f"barrier.brake_accel_mps2 ({bar.brake_accel_mps2}) + "
                f"max(1, r_h/r_v) × barrier.neighbor_accel_max_mps2 "
                f"({bar.bound_scale:.3g} × {bar.neighbor_accel_max_mps2}) = {need:.3f} m/s² "
                f"exceeds what the vehicle always delivers, {have:.3f} m/s² = "
                "min(vehicle.accel_hor_max_mps2 × cos 22.5°, "
                "vehicle.accel_vert_max_mps2 × barrier.r_h_m / barrier.r_v_m)"
            )
        need_h = bar.brake_hor_mps2 + bar.neighbor_accel_max_mps2
        have_h = self.vehicle.accel_hor_max_mps2 * math.cos(math.pi / 8)
        if need_h > have_h + 1e-9:
            raise ConfigError(
                "the horizontal-separation barrier is not a valid CBF with this configuration: "
                f"barrier.brake_accel_hor_mps2 ({bar.brake_hor_mps2}) + "
                f"barrier.neighbor_accel_max_mps2 ({bar.neighbor_accel_max_mps2}) = "
                f"{need_h:.3f} m/s² exceeds vehicle.accel_hor_max_mps2 × cos 22.5° = "
                f"{have_h:.3f} m/s²"
            )
        loss = self.hold_loss_share
        if loss > 1.0:
            raise ConfigError(
                "the barrier is not a valid sampled-data CBF with this configuration: "
                f"barrier.alpha_per_s ({bar.alpha_per_s}) × the tick period "
                f"({self.vehicle.hold_s:.3g} s = 1 / daemon.tick_hz) lets a row lose "
                f"{loss:.2f} of h within one tick (more than all of it); lower "
                "barrier.alpha_per_s or raise daemon.tick_hz"
            )


@dataclass(frozen=True)
class EstimatorConfig:
    """Neighbor estimator (docs/design.md §4.2) and error-bound model (docs/design.md §4.3).

    Scales normalise the network input (positions relative to the newest report, speeds);
    the bound also uses barrier.velocity_error_mps (ε_v) and
    barrier.neighbor_accel_max_mps2 (a_max), so barrier and bound assume the same envelope.
    """

    # imm: quiet CV, CV, coordinated turns at ±imm_turn_rate_dps and a horizontal constant
    # acceleration; raw: last report held (a baseline only)
    kind: Literal["nn", "kalman", "imm", "imm_nn", "raw"] = "kalman"
    bound: Literal["default", "paper", "none"] = "default"  # none: zero (a baseline only)
    gamma: float = field(default=1.5, metadata=rng(0.0, 1e6, open_lo=True))
    bound_sigmas: float = field(default=4.0, metadata=rng(0.0, 100.0))
    # 95 % horizontal radii (docs/design.md §4.3) for reports that state none.
    default_accuracy_m: float = field(default=10.0, metadata=rng(0.0, 1e5, open_lo=True))
    default_velocity_accuracy_mps: float = field(default=2.5, metadata=rng(0.0, 1e4, open_lo=True))
    cv_damping_per_s: float = field(default=0.001, metadata=rng(0.0, 10.0, open_lo=True))
    hidden: int = field(default=24, metadata=rng(1, 1024))
    learning_rate: float = field(default=0.5, metadata=rng(0.0, 1e6))
    dead_zone: float = field(default=1.0, metadata=rng(0.0, 100.0))
    sigma_mod: float = field(default=0.02, metadata=rng(0.0, 1e3))
    weight_max: float = field(default=20.0, metadata=rng(0.0, 1e6, open_lo=True))
    length_scale_m: float = field(default=100.0, metadata=rng(0.0, 1e7, open_lo=True))
    speed_scale_mps: float = field(default=10.0, metadata=rng(0.0, 1e4, open_lo=True))
    kalman_accel_psd: float = field(default=1.0, metadata=rng(0.0, 1e6, open_lo=True))
    # The IMM's models (kind "imm"): a quiet constant velocity of PSD `imm_quiet_accel_psd`
    # (straight flight), a manoeuvring one of `kalman_accel_psd`, and coordinated turns at
    # ± `imm_turn_rate_dps` with white-noise acceleration of `imm_turn_accel_psd`. Each
    # model stays in force over one second with probability `imm_stay_per_s`, else
    # switches to any other alike (a continuous-time chain: the same whatever the report
    # rate; above 1/M = 1/5, which would be no memory at all).
    imm_turn_rate_dps: float = field(default=4.0, metadata=rng(0.0, 90.0, open_lo=True))
    imm_turn_accel_psd: float = field(default=0.3, metadata=rng(0.0, 1e6, open_lo=True))
    imm_quiet_accel_psd: float = field(default=0.001, metadata=rng(0.0, 1e6, open_lo=True))
    imm_stay_per_s: float = field(default=0.99, metadata=rng(0.26, 0.999))
    # ... and a horizontal constant acceleration with white jerk of this PSD (m²/s⁵),
    # vertically a constant velocity of `imm_quiet_accel_psd`.
    imm_jerk_psd: float = field(default=0.1, metadata=rng(0.0, 1e6, open_lo=True))
    # The IMM with a learned residual acceleration (kind "imm_nn", docs/design.md §4.2):
    # linear and `residual_hidden` tanh features of the state about the track's mean
    # position, weights of prior σ `residual_weight_sd` fitted over `residual_memory_s`,
    # used after `residual_min_reports` reports while what they take off the track's squared
    # miss is positive by `residual_gate_z` standard errors and not negative over the last
    # `residual_recent_s`; ‖â‖ at most `residual_accel_max_mps2`.
    residual_hidden: int = field(default=8, metadata=rng(0, 1024))
    residual_weight_sd: float = field(default=0.3, metadata=rng(0.0, 1e6, open_lo=True))
    residual_memory_s: float = field(default=200.0, metadata=rng(0.0, 1e5, open_lo=True))
    residual_min_reports: int = field(default=20, metadata=rng(0, 100_000))
    residual_gate_z: float = field(default=2.0, metadata=rng(0.0, 100.0))
    residual_recent_s: float = field(default=20.0, metadata=rng(0.0, 1e5, open_lo=True))
    residual_accel_max_mps2: float = field(default=3.0, metadata=rng(0.0, 100.0))
    # The share of a report's stated error variance that may be a slowly varying bias
    # (GNSS-like: no filtering averages it out). The bound's position σ is then never below
    # √(share) × the report's σ; 0 takes every report's error as white.
    bias_share: float = field(default=0.0, metadata=rng(0.0, 1.0))
    retire_after_s: float = field(default=20.0, metadata=rng(0.0, 1e5, open_lo=True))
    max_speed_mps: float = field(default=300.0, metadata=rng(0.0, 1e4, open_lo=True))
    future_tolerance_s: float = field(default=0.5, metadata=rng(0.0, 60.0))
    # Older at arrival (receive time minus measurement time) is refused: a stale report says
    # little, and predicting it forward costs time in the receive path (found by fuzzing).
    max_report_age_s: float = field(default=5.0, metadata=rng(0.0, 600.0, open_lo=True))
    max_tracks: int = field(default=1000, metadata=rng(1, 100_000))
    # One aircraft heard on several sources is one track (companion.core.association):
    # merged after at least this many consecutive gated, unbiased reports spanning this
    # long, and enough of them to tell apart two aircraft `association_resolution_m` apart;
    # a merged track's bound grows by that resolution. Not for kind "raw" (the baseline).
    associate: bool = True
    association_min_reports: int = field(default=5, metadata=rng(2, 1000))
    association_min_span_s: float = field(default=3.0, metadata=rng(0.0, 600.0))
    association_resolution_m: float = field(default=20.0, metadata=rng(0.0, 1e4, open_lo=True))
    seed: int = 0


@dataclass(frozen=True)
class LinkConfig:
    """MAVLink endpoints, in pymavlink's connection-string style.

    `vehicle`: the autopilot (PX4 SITL default: listen on 14540, where PX4 sends).
    `upstream`: in filter mode, where an offboard program sends its setpoints ("" = none).
    On `udpin` links the reply address is pinned to the sender of the first frame that
    parses (good CRC), comes from the expected system (`vehicle_sysid`/`vehicle_compid`, or
    `upstream_sysid`) and, with signing, is correctly signed; datagrams from any other
    address are refused until the pinned peer has been silent `peer_timeout_s`.
    `signing_key_file`: MAVLink 2 signing on both links (32 raw bytes or 64 hex characters,
    as `sim-bridge --signing-key` reads): outgoing frames signed with `signing_link_id`,
    unsigned or badly signed frames refused (no message is allowed unsigned: every one the
    companion reads feeds the control). `signing_timestamp_file` keeps the signing
    timestamp monotonic across restarts ("" = `{daemon.log_dir}/signing-timestamp`).
    """

    vehicle: str = "udpin:127.0.0.1:14540"
    backend: Literal["pymavlink", "mavsdk"] = "pymavlink"
    upstream: str = ""
    upstream_sysid: int = field(default=2, metadata=rng(1, 255))
    vehicle_sysid: int = field(default=1, metadata=rng(1, 255))
    vehicle_compid: int = field(default=1, metadata=rng(0, 255))
    own_compid: int = field(default=191, metadata=rng(1, 255))
    peer_timeout_s: float = field(default=2.0, metadata=rng(0.0, 3600.0, open_lo=True))
    signing_key_file: str = ""
    signing_link_id: int = field(default=1, metadata=rng(0, 255))
    signing_timestamp_file: str = ""

    def __post_init__(self) -> None:
        if self.signing_key_file and self.backend == "mavsdk":
            raise ConfigError(
                "link.signing_key_file is set but link.backend = 'mavsdk': MAVSDK has no "
                "MAVLink signing (mavsdk_server owns the link); use backend = 'pymavlink'"
            )


@dataclass(frozen=True)
class TrafficConfig:
    """Which neighbor reports are used: ADS-B (ADSB_VEHICLE), cooperative vehicles
    (GLOBAL_POSITION_INT of other systems), Remote ID (OPEN_DRONE_ID_LOCATION, with
    OPEN_DRONE_ID_BASIC_ID for the identity) and UTM (UTM_GLOBAL_POSITION)."""

    own_icao: int = field(default=0, metadata=rng(0, 0xFFFFFF))
    # Our own Remote ID transmitter's id_or_mac as a receiver reports it (its MAC, or the ID
    # text): its reports are dropped ("": none).
    own_remote_id: str = ""
    max_range_m: float = field(default=10_000.0, metadata=rng(0.0, 1e6, open_lo=True))
    max_alt_diff_m: float = field(default=1_000.0, metadata=rng(0.0, 1e5, open_lo=True))
    adsb_accuracy_m: float = field(default=15.0, metadata=rng(0.0, 1e4, open_lo=True))
    adsb_velocity_accuracy_mps: float = field(default=2.5, metadata=rng(0.0, 1e3, open_lo=True))
    adsb_latency_s: float = field(default=0.0, metadata=rng(0.0, 10.0))
    # The latency `tslc` cannot show (its whole-second resolution): reports are dated at
    # its middle and the bound covers ± half of it (‖v̂‖ × half).
    adsb_hidden_latency_s: float = field(default=1.0, metadata=rng(0.0, 10.0))
    # A pressure (QNH) altitude's largest offset from the geometric height: the bound holds
    # it vertically only, and the barrier also certifies by horizontal separation without it.
    pressure_altitude_extra_m: float = field(default=30.0, metadata=rng(0.0, 1e4))
    cooperative_accuracy_m: float = field(default=5.0, metadata=rng(0.0, 1e4, open_lo=True))
    cooperative_velocity_accuracy_mps: float = field(
        default=1.0, metadata=rng(0.0, 1e3, open_lo=True)
    )
    # Remote ID (OPEN_DRONE_ID_LOCATION): the accuracies its enums state, these when they say
    # "unknown" (30 m and 3 m/s: the FAA's Remote ID rule's 95 % requirements).
    remote_id_accuracy_m: float = field(default=30.0, metadata=rng(0.0, 1e4, open_lo=True))
    remote_id_velocity_accuracy_mps: float = field(
        default=3.0, metadata=rng(0.0, 1e3, open_lo=True)
    )
    # The geoid's height above the WGS-84 ellipsoid here (N = HAE − AMSL, e.g. +47 m at
    # Zurich): Remote ID's geodetic altitude is ellipsoidal, the NED origin's is AMSL.
    geoid_height_m: float = field(default=0.0, metadata=rng(-120.0, 100.0))
    # Remote ID's barometric altitude is against 1013.25 hPa, not QNH: when it is the only
    # altitude, it may be off by this much, vertically only (≈ 8 m per hPa of QNH deviation).
    remote_id_baro_extra_m: float = field(default=150.0, metadata=rng(0.0, 1e4))
    # When the message's timestamp is unknown: dated this much before receipt, ± the same
    # (Remote ID requires a position no older than 1 s).
    remote_id_unknown_age_s: float = field(default=0.5, metadata=rng(0.0, 10.0))
    # UTM_GLOBAL_POSITION: its 1-σ accuracies as 95 % radii, these when it states 0.
    utm_accuracy_m: float = field(default=30.0, metadata=rng(0.0, 1e4, open_lo=True))
    utm_velocity_accuracy_mps: float = field(default=3.0, metadata=rng(0.0, 1e3, open_lo=True))
    # The fastest a neighbor heard on each source flies (3-D ground speed, m/s; 0: no bound).
    # Between reports its position then lies within speed × age of where it was reported, so
    # the bound's growth saturates (companion.core.bound: the reachable ball). A claim
    # about the traffic, like barrier.neighbor_accel_max_mps2: the certificate holds for
    # traffic inside it. ADS-B's emitter category UAV (14) has its own.
    adsb_speed_max_mps: float = field(default=0.0, metadata=rng(0.0, 1e3))
    adsb_uav_speed_max_mps: float = field(default=0.0, metadata=rng(0.0, 1e3))
    cooperative_speed_max_mps: float = field(default=0.0, metadata=rng(0.0, 1e3))
    remote_id_speed_max_mps: float = field(default=0.0, metadata=rng(0.0, 1e3))
    utm_speed_max_mps: float = field(default=0.0, metadata=rng(0.0, 1e3))
    adsb: bool = True
    cooperative: bool = True
    remote_id: bool = True
    utm: bool = True

    def deaf(self) -> TrafficConfig:
        """This configuration with every source it switches off (`companion.sources`)."""
        off: dict[str, Any] = {s.enable: False for s in SOURCES.values() if s.enable}
        return replace(self, **off)

    def speed_max(self, source: str, emitter_type: int | None = None) -> float | None:
        """The configured speed bound of a report from `source` (ADS-B: by `emitter_type`
        too); None where none is configured."""
        key = SOURCES[source].speed_key
        if source == "adsb" and emitter_type == _ADSB_EMITTER_UAV:
            key = "adsb_uav_speed_max_mps"
        cap = float(getattr(self, key))
        return cap if cap > 0.0 else None


@dataclass(frozen=True)
class DaemonConfig:
    """Control loop, nominal command and offboard discipline of `companion run`.

    mode "goal": fly to `destination_ned_m` at goal.cruise_mps; mode "filter": pass on the
    upstream program's velocity setpoints, filtered; mode "monitor": track, certify and
    alert (COLLISION, STATUSTEXT, the log) on the vehicle's own motion, but never send a
    setpoint or a mode change: the command it would have sent goes in the tick record;
    mode "shield": the autopilot flies its own mission (AUTO.MISSION, AUTO) and the companion
    watches as in monitor mode; when the certified filter would change that motion it takes
    over (OFFBOARD, GUIDED), flies towards the mission's current waypoint, and hands the mode
    back after `shield_clear_s` without an intervention (docs/design.md §5).
    """

    tick_hz: float = field(default=50.0, metadata=rng(10.0, 200.0))
    mode: Literal["goal", "filter", "monitor", "shield"] = "goal"
    destination_ned_m: tuple[float, float, float] = (0.0, 0.0, -10.0)
    own_state_timeout_s: float = field(default=0.5, metadata=rng(0.0, 10.0, open_lo=True))
    upstream_timeout_s: float = field(default=0.5, metadata=rng(0.0, 10.0, open_lo=True))
    request_offboard: bool = False
    hold_on_exit: bool = True
    statustext_interval_s: float = field(default=2.0, metadata=rng(0.0, 600.0))
    heartbeat_hz: float = field(default=1.0, metadata=rng(0.1, 10.0))
    status_hz: float = field(default=1.0, metadata=rng(0.1, 50.0))
    log_dir: str = "logs"
    # Bounded logs (companion.logs.flightlog.FlightRecorder): parts rotated at `log_max_mb`, the
    # newest `log_keep` parts in log_dir kept, logging paused below `log_min_free_mb` of free
    # space and after any write error, retried every `log_retry_s`; closed parts zstd-compressed.
    log_max_mb: float = field(default=100.0, metadata=rng(0.01, 1e6))
    log_keep: int = field(default=50, metadata=rng(1, 100_000))
    log_min_free_mb: float = field(default=64.0, metadata=rng(0.0, 1e6))
    log_retry_s: float = field(default=10.0, metadata=rng(0.1, 3600.0))
    log_compress: bool = True
    # "cpa_switch": the AP_Avoidance-style baseline (companion.core.cpa), for comparisons only.
    # cpa_horizon_s and cpa_distance_factor (× r_h, r_v) also define a "low" COLLISION threat.
    avoidance: Literal["cbf", "cpa_switch"] = "cbf"
    cpa_horizon_s: float = field(default=20.0, metadata=rng(0.0, 600.0, open_lo=True))
    cpa_distance_factor: float = field(default=2.0, metadata=rng(1.0, 100.0))
    cpa_recover_s: float = field(default=2.0, metadata=rng(0.0, 600.0))
    # Shield mode: the mode switch of a takeover is assumed to take at most takeover_delay_s
    # (the barrier's dead time is at least this; each measured one is logged, a longer one
    # warned of); the mission is handed back after shield_clear_s without an intervention.
    takeover_delay_s: float = field(default=0.5, metadata=rng(0.0, 10.0))
    shield_clear_s: float = field(default=3.0, metadata=rng(0.0, 600.0))


_TOPIC_UNSAFE = frozenset("/+#\0 ")


@dataclass(frozen=True)
class MqttConfig:
    """Live status for the ground and the fleet neighbor feed over MQTT (optional).

    Topics (see docs/mqtt.md): `{topic_prefix}/{client_id}/status|events|availability` and
    `{fleet_prefix}/{geohash cell}/{client_id}` for fleet position reports. `client_id`
    ("" = "companion-{link.vehicle_sysid}") names this companion in every topic; brokers'
    ACLs key on it. With `enabled = false`, or the broker unreachable, nothing about
    flight changes.
    """

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = field(default=1883, metadata=rng(1, 65535))
    client_id: str = ""
    username: str = ""
    password: str = ""
    tls: bool = False
    ca_file: str = ""
    cert_file: str = ""
    key_file: str = ""
    keepalive_s: int = field(default=10, metadata=rng(2, 3600))
    topic_prefix: str = "companion"
    status_hz: float = field(default=5.0, metadata=rng(0.1, 50.0))
    events_queue: int = field(default=256, metadata=rng(1, 100_000))
    reconnect_min_s: float = field(default=0.5, metadata=rng(0.05, 60.0))
    reconnect_max_s: float = field(default=10.0, metadata=rng(0.1, 3600.0))
    acl_check_s: float = field(default=3.0, metadata=rng(0.1, 60.0))
    fleet: bool = False
    fleet_prefix: str = "fleet"
    fleet_publish_hz: float = field(default=2.0, metadata=rng(0.1, 50.0))
    geohash_precision: int = field(default=6, metadata=rng(1, 9))
    fleet_max_age_s: float = field(default=3.0, metadata=rng(0.0, 60.0, open_lo=True))
    fleet_future_tolerance_s: float = field(default=0.5, metadata=rng(0.0, 60.0))
    fleet_accuracy_m: float = field(default=5.0, metadata=rng(0.0, 1e4, open_lo=True))

    def __post_init__(self) -> None:
        for key in ("client_id", "topic_prefix", "fleet_prefix"):
            value = getattr(self, key)
            if any(c in _TOPIC_UNSAFE for c in value):
                raise ConfigError(
                    f"mqtt.{key} = {value!r} must not contain '/', '+', '#', NUL or spaces"
                )
        for key in ("topic_prefix", "fleet_prefix"):
            if not getattr(self, key):
                raise ConfigError(f"mqtt.{key} must not be empty")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ConfigError("mqtt.reconnect_max_s must be at least mqtt.reconnect_min_s")
        if bool(self.cert_file) != bool(self.key_file):
            raise ConfigError("mqtt.cert_file and mqtt.key_file go together")
        if (self.ca_file or self.cert_file) and not self.tls:
            raise ConfigError("mqtt.ca_file/cert_file are set but mqtt.tls = false")
        if self.password and not self.username:
            raise ConfigError("mqtt.password is set without mqtt.username")
        # The TLS files are read (and their absence refused) when the link starts, not here:
        # configuration does no I/O, so a TLS flight's log replays on another machine.


@dataclass(frozen=True)
class LiveViewConfig:
    """The live view over the Foxglove WebSocket protocol (companion.logs.liveview); off by
    default. Loopback by default: the protocol has no authentication."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = field(default=8765, metadata=rng(0, 65535))
    rate_hz: float = field(default=10.0, metadata=rng(0.1, 200.0))


@dataclass(frozen=True)
class CompanionConfig:
    """The whole companion configuration file (one TOML, every section optional)."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    qp: QpConfig = field(default_factory=QpConfig)
    goal: GoalConfig = field(default_factory=GoalConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    mqtt: MqttConfig = field(default_factory=MqttConfig)
    liveview: LiveViewConfig = field(default_factory=LiveViewConfig)

    @property
    def filter(self) -> FilterConfig:
        """The filter's parameters: the vehicle holds each command for a tick
        (`VehicleConfig.hold_s`), and in shield mode the barrier's dead time covers the
        takeover (at least `daemon.takeover_delay_s`)."""
        bar = self.barrier
        if self.daemon.mode == "shield" and bar.reaction_delay_s < self.daemon.takeover_delay_s:
            bar = replace(bar, reaction_delay_s=self.daemon.takeover_delay_s)
        veh = replace(self.vehicle, hold_s=1.0 / self.daemon.tick_hz)
        return FilterConfig(veh, bar, self.qp, self.goal)

    def __post_init__(self) -> None:
        _ = self.filter
        d = self.daemon
        if d.mode == "shield" and (d.avoidance != "cbf" or not self.barrier.lag_model):
            raise ConfigError(
                "daemon.mode = 'shield' needs daemon.avoidance = 'cbf' and barrier.lag_model = "
                "true (the takeover's dead time is a term of the lag model's standoff)"
            )

    @property
    def mqtt_id(self) -> str:
        """This companion's name in MQTT topics."""
        return self.mqtt.client_id or f"companion-{self.link.vehicle_sysid}"


def redacted(cfg: CompanionConfig) -> dict[str, Any]:
    """The configuration as plain data with every secret (`SECRET_KEYS`) replaced by
    `REDACTED`: what flight logs, status and the tools' written configurations carry."""
    data = asdict(cfg)
    for part in fields(cfg):  # derived fields are not keys: the data loads again
        for f in fields(getattr(cfg, part.name)):
            if f.metadata.get("derived"):
                del data[part.name][f.name]
    for dotted in SECRET_KEYS:
        section, key = dotted.split(".")
        if data[section][key]:
            data[section][key] = REDACTED
    return data


def load_config(path: Path) -> CompanionConfig:
    """Read and validate a companion TOML file."""
    return load_section(CompanionConfig, read_toml(path))
