"""Point-mass multicopter with PX4-like velocity loop: first-order lag and limits.

Model (NED): ṗ = v,  v̇ = sat((clip(u) − v) / τ). `clip` limits the setpoint's horizontal
norm and vertical magnitude to the speed limits (PX4 clips setpoints the same way), `sat`
limits the horizontal acceleration norm and the vertical acceleration. The same functions
are used by the simulator (truth) and by the safety filter (its model of the vehicle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.config import VehicleConfig

Vec = NDArray[np.float64]


def _limit(vec: Vec, hor_max: float, vert_max: float) -> Vec:
    """Copy of NED vector (3,) with its horizontal norm ≤ hor_max and |down| ≤ vert_max."""
    out = np.array(vec, dtype=float, copy=True)
    hor = float(np.hypot(out[0], out[1]))
    if hor > hor_max:
        out[:2] *= hor_max / hor
    out[2] = np.clip(out[2], -vert_max, vert_max)
    return out


def clip_setpoint(u_ned_mps: Vec, limits: VehicleConfig) -> Vec:
    """Velocity setpoint (3,) limited to the vehicle's horizontal and vertical speed."""
    return _limit(u_ned_mps, limits.speed_hor_max_mps, limits.speed_vert_max_mps)


def velocity_rate(u_ned_mps: Vec, v_ned_mps: Vec, limits: VehicleConfig) -> Vec:
    """v̇ (3,) in m/s² produced by setpoint `u` at velocity `v` (lag, then accel limits)."""
    a = (clip_setpoint(u_ned_mps, limits) - v_ned_mps) / limits.tau_s
    return _limit(a, limits.accel_hor_max_mps2, limits.accel_vert_max_mps2)


def effective_setpoint(u_ned_mps: Vec, v_ned_mps: Vec, limits: VehicleConfig) -> Vec:
    """The setpoint an unsaturated lag would need to produce the same v̇ as `u`.

    u_eff = v + τ·v̇(u). Barrier rows are linear in u under the unsaturated lag, so checking
    them at u_eff checks the true (saturated) response to `u`.
    """
    return v_ned_mps + limits.tau_s * velocity_rate(u_ned_mps, v_ned_mps, limits)


@dataclass
class VehicleState:
    """Position and velocity in local NED."""

    p_ned_m: Vec
    v_ned_mps: Vec


class PointMassVehicle:
    """Truth model of the own vehicle; `step` integrates the lagged response to a setpoint.

    `disturbance_accel_mps2` (3,) is added to v̇ and stands for wind gusts the velocity loop
    has not yet rejected.
    """

    def __init__(self, limits: VehicleConfig, p_ned_m: Vec, v_ned_mps: Vec | None = None) -> None:
        self.limits = limits
        self.state = VehicleState(
            np.asarray(p_ned_m, dtype=float).copy(),
            np.zeros(3) if v_ned_mps is None else np.asarray(v_ned_mps, dtype=float).copy(),
        )

    def step(
        self, u_ned_mps: Vec, dt_s: float, disturbance_accel_mps2: Vec | None = None
    ) -> VehicleState:
        """Advance by `dt_s` holding setpoint `u`; sub-steps keep the lag integration accurate."""
        n_sub = max(1, int(np.ceil(dt_s / (self.limits.tau_s / 20.0))))
        h = dt_s / n_sub
        p, v = self.state.p_ned_m, self.state.v_ned_mps
        dist = np.zeros(3) if disturbance_accel_mps2 is None else disturbance_accel_mps2
        for _ in range(n_sub):  # midpoint (RK2) integration
            a1 = velocity_rate(u_ned_mps, v, self.limits) + dist
            a2 = velocity_rate(u_ned_mps, v + 0.5 * h * a1, self.limits) + dist
            v_next = v + h * a2
            p = p + 0.5 * h * (v + v_next)
            v = v_next
        self.state = VehicleState(p, v)
        return self.state
