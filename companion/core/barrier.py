"""AI-CBF rows, one per neighbor, vectorised (DESIGN 3.3, paper (22)-(24)).

Each neighbor i gives one linear constraint on the velocity setpoint u (NED, m/s):

    coef_i · u ≥ rhs_i

Shapes: own p, v (3,); neighbor estimates p̂, v̂ (N, 3); bounds b, ḃ (N,). Results (N, 3)
and (N,). Sign convention: d = p − p̂ points from the neighbor to us; the closing speed
c = −n·(v − v̂) is positive while the two approach.

Distance form (default), with Q = diag(1, 1, (r_h/r_v)²), ρ = ‖d‖_Q, n = ∇ρ = Q d / ρ:

* kinematic (lag_model = false, ṗ = u):   h = ρ − (r_h + b)
* lagged vehicle (v̇ = (u − v)/τ):          h = ρ − (r_h + b) − τ c − c₊² / (2 a_brake)

The lag form subtracts the distance the vehicle still covers while its velocity loop
responds (τ c) and the braking distance at a_brake; u enters ḣ through v̇, so the row keeps
relative degree one. The closing speed is taken pessimistically (c + ‖n‖ ε_v) and the
neighbor's unknown acceleration at its bound, so rows are robust to the velocity-estimate
error ε_v and to a manoeuvring neighbor. Paper form: h = ρ² − b − r_h (as printed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.config import BarrierConfig, VehicleConfig

Arr = NDArray[np.float64]

_EPS_DIST_M = 1e-6


@dataclass(frozen=True)
class NeighborEstimates:
    """Estimated neighbor states and position-error bounds, N rows (local NED)."""

    p_ned_m: Arr  # (N, 3)
    v_ned_mps: Arr  # (N, 3)
    bound_m: Arr  # (N,)  b_i, bound on the position error of the estimate
    bound_rate_mps: Arr  # (N,)  ḃ_i

    @property
    def n(self) -> int:
        return int(self.p_ned_m.shape[0])

    @staticmethod
    def empty() -> NeighborEstimates:
        return NeighborEstimates(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0))

    @staticmethod
    def exact(p_ned_m: Arr, v_ned_mps: Arr) -> NeighborEstimates:
        """Perfect knowledge: zero bound."""
        p = np.atleast_2d(np.asarray(p_ned_m, dtype=float))
        v = np.atleast_2d(np.asarray(v_ned_mps, dtype=float))
        return NeighborEstimates(p, v, np.zeros(len(p)), np.zeros(len(p)))

    def select(self, idx: NDArray[np.intp]) -> NeighborEstimates:
        return NeighborEstimates(
            self.p_ned_m[idx], self.v_ned_mps[idx], self.bound_m[idx], self.bound_rate_mps[idx]
        )


@dataclass(frozen=True)
class BarrierRows:
    """coef (N, 3) · u ≥ rhs (N,); h (N,) barrier values; valid (N,) finite inputs."""

    coef: Arr
    rhs: Arr
    h: Arr
    valid: NDArray[np.bool_]

    @property
    def n(self) -> int:
        return int(self.h.shape[0])


def q_weights(cfg: BarrierConfig) -> Arr:
    """Diagonal of Q (3,): ellipsoid with horizontal radius r_h and vertical radius r_v."""
    return np.array([1.0, 1.0, (cfg.r_h_m / cfg.r_v_m) ** 2])


def q_distance(d_ned_m: Arr, cfg: BarrierConfig) -> Arr:
    """ρ = ‖d‖_Q for d (..., 3); ρ ≥ r_h means outside the protection ellipsoid."""
    out: Arr = np.sqrt(np.sum(q_weights(cfg) * np.asarray(d_ned_m) ** 2, axis=-1))
    return out


def barrier_rows(
    p_ned_m: Arr,
    v_ned_mps: Arr,
    est: NeighborEstimates,
    cfg: BarrierConfig,
    vehicle: VehicleConfig,
) -> BarrierRows:
    """One AI-CBF row per neighbor for own position p, velocity v (both (3,))."""
    n_nb = est.n
    if n_nb == 0:
        return BarrierRows(np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool))
    with np.errstate(invalid="ignore", over="ignore"):
        valid = (
            np.all(np.isfinite(est.p_ned_m), axis=1)
            & np.all(np.isfinite(est.v_ned_mps), axis=1)
            & np.isfinite(est.bound_m)
            & np.isfinite(est.bound_rate_mps)
            & (est.bound_m >= 0.0)
        )
    p_hat = np.where(valid[:, None], est.p_ned_m, 0.0)
    v_hat = np.where(valid[:, None], est.v_ned_mps, 0.0)
    b = np.where(valid, est.bound_m, 0.0)
    b_dot = np.where(valid, est.bound_rate_mps, 0.0)

    qw = q_weights(cfg)
    d = p_ned_m[None, :] - p_hat
    rho = np.sqrt(np.sum(qw * d * d, axis=1))
    coincident = rho < _EPS_DIST_M
    # Coincident positions have no gradient: push north (any unit direction is a valid choice).
    d = np.where(coincident[:, None], np.array([_EPS_DIST_M, 0.0, 0.0]), d)
    rho = np.maximum(rho, _EPS_DIST_M)
    qd = qw * d
    n_vec = qd / rho[:, None]
    n_norm = np.linalg.norm(n_vec, axis=1)
    k = cfg.alpha_per_s
    eps_v = cfg.velocity_error_mps

    if cfg.form == "paper":
        grad = 2.0 * qd
        g_norm = np.linalg.norm(grad, axis=1)
        h = rho**2 - b - cfg.r_h_m
        coef = grad
        rhs = np.sum(grad * v_hat, axis=1) + g_norm * eps_v + b_dot - k * h
    elif not cfg.lag_model:
        h = rho - (cfg.r_h_m + b)
        coef = n_vec
        rhs = np.sum(n_vec * v_hat, axis=1) + n_norm * eps_v + b_dot - k * h
    else:
        tau = vehicle.tau_s
        a_b = cfg.brake_accel_mps2
        w = v_ned_mps[None, :] - v_hat
        n_w = np.sum(n_vec * w, axis=1)
        closing = -n_w + n_norm * eps_v
        closing_pos = np.maximum(closing, 0.0)
        brake = tau * closing + closing_pos**2 / (2.0 * a_b)
        brake_slope = tau + closing_pos / a_b  # dβ/dc > 0
        h = rho - (cfg.r_h_m + b) - brake
        # ṅ·w = (wᵀQw − (n·w)²)/ρ ≥ 0: turning away lowers the closing speed.
        turn = np.maximum(np.sum(qw * w * w, axis=1) - n_w**2, 0.0) / rho
        # ḣ = n·w − ‖n‖ε_v − ḃ + β'(turn + n·(u − v)/τ − ‖n‖ a_nb) ≥ −k h, divided by β'/τ.
        scale = tau / brake_slope
        coef = n_vec
        rhs = (
            np.sum(n_vec * v_ned_mps[None, :], axis=1)
            + scale * (-n_w + n_norm * eps_v + b_dot - k * h)
            + tau * (n_norm * cfg.neighbor_accel_max_mps2 - turn)
        )
    return BarrierRows(
        coef=np.where(valid[:, None], coef, 0.0),
        rhs=np.where(valid, rhs, 0.0),
        h=np.where(valid, h, np.nan),
        valid=valid,
    )
