"""The error bound of a track's estimate: the ball holding the true neighbor (docs/design.md §4.3).

Accuracy, one semantic everywhere: `accuracy_m` is the 95 % horizontal radius of the position
error (ADS-B NACp's EPU), √(−2 ln 0.05) ≈ 2.448 σ for a Gaussian error of σ per axis
(`SIGMAS_PER_ACCURACY`); velocity accuracies alike. The estimators' gains use exactly that σ
as their measurement noise.

Error bound b on the *position* error of the estimate (`form = "default"`):

    b = max(k σ_P, ‖ỹ‖/√γ) + δt (‖v̂‖ + k σ_V) + D + e_v a + ½ a a²,   e_v = max(ε_v, k σ_V) + ‖F̂_p‖
    ḃ = e_v + a·age,   b̈ = a = a_max + ‖F̂_v‖

(δt V instead of the hidden-latency term where the report's speed bound V ≤ k σ_V:
`hidden_m`), ỹ the last innovation, a the age of the newest used report, σ_P and σ_V the
largest standard deviations (√λ_max) of the filter's position and velocity covariance blocks
after that report (σ_P² plus `bias_share` × the report's σ²: the slowly varying part of its
error, which no filtering averages out), D = association_resolution_m on a track that
another source's identity was ever merged into (two aircraft closer than D may be one track:
companion.core.association; else 0), k = bound_sigmas (4: 99.9 % of a 3-D Gaussian error
norm), and δt the report time's uncertainty (half the whole-second `tslc` resolution for
ADS-B: the latency it hides), F̂ = Ŵᵀφ the network's learned term (rate and acceleration
parts, `Rates`; zero for the model-based filters: the learned drift is inside the bound, and
the barrier's assumption A2 holds for the NN only while ‖F̂_v‖ is small). An altitude's
offset bound adds vertically, and its tilt into the origin's horizontal plane in every
direction.

This is where the neighbor's velocity error and acceleration a_max are counted, once: the
barrier rows add nothing for them (companion.core.barrier). `form = "paper"` keeps (21):
b = ‖ỹ‖/√γ, ḃ = b̈ = 0. `form = "none"`: b = ḃ = b̈ = 0 (baseline). With a speed bound V,
the reachable ball (`reachable`) is offered beside: where the estimate was at the last
report, with the bound then plus V times the age.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.core.barrier import NeighborEstimates
from companion.core.report import SIGMAS_PER_ACCURACY

Arr = NDArray[np.float64]

# The smallest radius of curvature of the WGS-84 ellipsoid (meridional, at the equator,
# a(1 − e²)): an altitude error along a neighbor's local vertical, D metres away, has a
# horizontal part of at most D / this in the local NED frame of the origin.
_EARTH_RADIUS_MIN_M = 6_335_439.0


@dataclass(frozen=True)
class Noise:
    """A report's stated uncertainty: 95 % radii (m, m/s), time half-width (s) and the
    bound on its altitude's offset (m)."""

    accuracy_m: float
    velocity_accuracy_mps: float
    time_uncertainty_s: float
    altitude_error_m: float
    speed_max_mps: float = math.inf  # the report's stated speed bound (inf: none)

    @property
    def sigma_m(self) -> float:
        return self.accuracy_m / SIGMAS_PER_ACCURACY

    @property
    def sigma_v_mps(self) -> float:
        return self.velocity_accuracy_mps / SIGMAS_PER_ACCURACY


class NoiseEntry(NamedTuple):
    """One identity's last report, as the bound of its track reads it."""

    hidden_m: float  # hidden-latency term δt (‖v̂‖ + k σ_V), or δt V (`hidden_m`)
    latency_ned_m: Arr  # its part along the velocity, δt v̂ (3,); zero for δt V
    sigma2_m2: float  # σ² of its position error
    alt_m: float  # its altitude offset bound
    tilt_m: float  # that offset's horizontal part at the report's distance (D / R_min)
    speed_max_mps: float  # its speed bound (inf: none)

    @staticmethod
    def of(hidden: tuple[float, Arr], noise: Noise, p_ned_m: Arr) -> NoiseEntry:
        tilt = noise.altitude_error_m * math.hypot(p_ned_m[0], p_ned_m[1]) / _EARTH_RADIUS_MIN_M
        return NoiseEntry(
            *hidden, noise.sigma_m**2, noise.altitude_error_m, tilt, noise.speed_max_mps
        )


class Rates(NamedTuple):
    """What an estimator's model says of states z (k, 6), as the bound reads it."""

    v_ned_mps: Arr  # (k, 3)
    a_ned_mps2: Arr  # (k, 3): zero for constant velocity
    drift_v_mps: Arr  # (k,) the learned term's rate part ‖F̂_p‖ (zero without a network)
    drift_a_mps2: Arr  # (k,) its acceleration part ‖F̂_v‖


@dataclass(frozen=True)
class BoundModel:
    """The bound's form and constants (`EstimatorConfig.bound`, `bound_sigmas`, `gamma`;
    the barrier's ε_v and a_max)."""

    form: str  # "default", "paper" or "none"
    sigmas: float
    gamma: float
    velocity_error_mps: float
    accel_max_mps2: float


# Columns of the track store's bound array (`COLUMNS_N` wide): what the bound reads, per
# storage row (a track now, or as it was before its last report).
COLUMNS: dict[str, int | slice] = {
    "origin": slice(0, 3),
    "z_now": slice(3, 9),  # state predicted to t_state (centred)
    "t_meas": 9,
    "innov_m": 10,  # ‖last position innovation‖
    # association_resolution_m once another identity is merged in (else 0): two aircraft
    # closer than that may be one track, and its ball must hold both.
    "merge_m": 11,
    "hidden_m": 12,  # ‖v̂‖·δt at the last report: hidden latency
    "vert_m": 13,  # the altitude's offset bound (vertical only)
    "tilt_m": 14,  # its horizontal part in the origin's frame (D/R)
    # √λ_max of the position and velocity blocks of the covariance, for the bound: they
    # change only at a report, so they are computed there and not every tick.
    "sd": slice(15, 17),
    # δt v̂ of a single identity's last report: the hidden latency's error lies on the
    # segment ±δt v̂ (its norm is inside hidden_m); zero on a merged track and where the
    # speed bound replaced the term (isotropic).
    "latency_ned_m": slice(17, 20),
    # The estimate's position at the last report (absolute) and the track's speed bound
    # (inf: none), for the reachable ball: current rows only.
    "p_meas": slice(20, 23),
    "speed_max_mps": 23,
}
COLUMNS_N = max(c.stop if isinstance(c, slice) else c + 1 for c in COLUMNS.values())


def ball(col: Arr, rates: Rates, model: BoundModel, t_s: float) -> tuple[NeighborEstimates, Arr]:
    """Estimates and bounds at t_s of gathered store rows `col` (k, COLUMNS_N) whose states'
    rates are `rates`, and each row's bound at its report (age 0; the default form only,
    else zeros)."""
    n = col.shape[0]
    z = col[:, COLUMNS["z_now"]]
    p = z[:, :3] + col[:, COLUMNS["origin"]]
    age = np.maximum(t_s - col[:, COLUMNS["t_meas"]], 0.0)
    innov = col[:, COLUMNS["innov_m"]] / math.sqrt(model.gamma)
    b_ddot = np.zeros(n)
    b_report = np.zeros(n)
    vert = lat = None
    if model.form == "none":
        b = np.zeros(n)
        b_dot = np.zeros_like(b)
    elif model.form == "paper":
        b = innov
        b_dot = np.zeros_like(b)
    else:
        sd = col[:, COLUMNS["sd"]]
        k = model.sigmas
        eps_v = np.maximum(model.velocity_error_mps, k * sd[:, 1]) + rates.drift_v_mps
        acc = model.accel_max_mps2 + rates.drift_a_mps2
        b0 = (
            np.maximum(innov, k * sd[:, 0])
            + col[:, COLUMNS["hidden_m"]]
            + col[:, COLUMNS["merge_m"]]
        )
        # An altitude offset passes through the filter unchanged (a constant position
        # offset is a solution of the CV model): it adds to the bound, vertically only
        # but for its tilt into the origin's horizontal plane (D/R, in b − b_v).
        vert = col[:, COLUMNS["vert_m"]]
        b_report = b0 + vert + col[:, COLUMNS["tilt_m"]]
        b = b_report + eps_v * age + 0.5 * acc * age**2
        b_dot = eps_v + acc * age
        b_ddot = acc
        if not vert.any():
            vert = None
        lat = col[:, COLUMNS["latency_ned_m"]]
    est = NeighborEstimates(p, rates.v_ned_mps, b, b_dot, b_ddot, rates.a_ned_mps2, vert, lat)
    return est, b_report


def reach_rows(
    est: NeighborEstimates,
    rows: slice,
    b_report: Arr,
    p_meas_ned_m: Arr,
    age_s: Arr,
    speed_max_mps: Arr,
) -> None:
    """Make `rows` of freshly built estimates (gathered from the tracks' current rows, so
    their vertical and latency parts are the current ones) the reachable balls of those
    tracks: where the estimate was at the last report (`p_meas_ned_m`), still, with the
    bound then (`b_report`) plus the speed bound V times the age. Sound whatever the motion
    model: the true neighbor was within that bound of it at the report (A1 at age 0) and
    has flown at most V·age since. Its growth ḃ = V does not accelerate (b̈ = 0, â = 0: A2
    holds), so it is the smaller ball after a long silence, and from the first report of a
    track whose reports carry no velocity (there ḃ = k σ_V of the velocity prior, 40 m/s).
    NaN rows: no bound (V infinite)."""
    with np.errstate(invalid="ignore"):
        est.bound_m[rows] = b_report + speed_max_mps * age_s
    est.p_ned_m[rows] = p_meas_ned_m
    est.v_ned_mps[rows] = 0.0
    est.a_ned_mps2[rows] = 0.0
    est.bound_rate_mps[rows] = speed_max_mps
    est.bound_accel_mps2[rows] = 0.0
    none = ~np.isfinite(speed_max_mps)
    if none.any():
        nan_rows(est, rows.start + np.flatnonzero(none))


def nan_rows(est: NeighborEstimates, rows: NDArray[np.intp]) -> None:
    """Mark `rows` of freshly built estimates as none (NaN: the barrier never picks them)."""
    for a in (est.p_ned_m, est.v_ned_mps, est.a_ned_mps2):
        a[rows] = np.nan
    for b in (est.bound_m, est.bound_rate_mps, est.bound_accel_mps2):
        b[rows] = np.nan
    if est.vertical_m is not None:
        est.vertical_m[rows] = np.nan


def block_sd(cov: Arr, bias_var: float) -> Arr:
    """√λ_max of the position and velocity blocks of a (6, 6) covariance, (2,): the worst
    direction's standard deviation, not a 3-D RMS. `bias_var` (m²) is added to the position
    block's: the part of the report error no filtering averages out (`bias_share`). The
    filter takes every report's error as white, so its P already holds the white part (and
    more); the sum is conservative at every report count."""
    pos = float(np.linalg.eigvalsh(cov[:3, :3])[-1]) + bias_var
    vel = float(np.linalg.eigvalsh(cov[3:, 3:])[-1])
    out: Arr = np.sqrt(np.maximum(np.array([pos, vel]), 0.0))
    return out


def hidden_m(noise: Noise, v_ned_mps: Arr, vel_sd: float, sigmas: float) -> tuple[float, Arr]:
    """Position error from a report's time uncertainty: δt (‖v̂‖ + k σ_V), and its part
    along the velocity, δt v̂ (3,): the true error δt' v (|δt'| ≤ δt, ‖v − v̂‖ ≤ k σ_V) lies
    on the segment ±δt v̂ plus a ball of δt k σ_V. It also lies in the ball of δt V, V the
    report's speed bound; where V ≤ k σ_V (a track whose velocity is still unknown) that
    ball is inside the other form along every direction, and it is returned, with no part
    along the velocity."""
    if noise.speed_max_mps <= sigmas * vel_sd:
        return noise.time_uncertainty_s * noise.speed_max_mps, np.zeros(3)
    speed = float(np.linalg.norm(v_ned_mps)) + sigmas * vel_sd
    along: Arr = noise.time_uncertainty_s * np.array(v_ned_mps, dtype=float)
    return noise.time_uncertainty_s * speed, along
