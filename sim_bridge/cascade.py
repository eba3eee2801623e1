"""A PX4-like vehicle that is *not* the companion's model: cascaded velocity loop.

The companion models its vehicle as v̇ = sat((clip(u) − v)/τ) (companion.core.vehicle). This
one is what a PX4 multicopter's velocity controller does, simplified (`[sim] vehicle_model =
"cascade"`):

    a_sp = K_p (clip(u) − v) + K_i ∫(clip(u) − v) dt      velocity PI (MPC_XY_VEL_P/I_ACC)
    a_sp limited to the acceleration limits (horizontal norm, vertical magnitude) and to the
         horizontal acceleration g·tan(tilt_max) that the tilt limit allows (MPC_TILTMAX_AIR)
    ȧ = (a_sp − a) / τ_att, with |ȧ| ≤ j_max per axis      attitude/thrust response, jerk
    v̇ = a + disturbance,  ṗ = v

K_p = 1/τ (the vehicle's τ, so that the two models agree on the first-order time scale) and
the integrator is frozen while the acceleration saturates (anti-windup). Simplifications: no
derivative term, no thrust curve, no yaw, the attitude loop as one first-order lag with a
jerk limit; the limits are those of the `VehicleConfig` it is given.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.config import VehicleConfig
from companion.core.vehicle import VehicleState, clip_setpoint

Arr = NDArray[np.float64]

GRAVITY_MPS2 = 9.80665
KI_PER_S2 = 0.4  # PX4 MPC_XY_VEL_I_ACC default
TAU_ATT_S = 0.1  # attitude and thrust response
JERK_MAX_MPS3 = 20.0
TILT_MAX_DEG = 45.0  # PX4 MPC_TILTMAX_AIR default


class CascadeVehicle:
    """Truth model with the `PointMassVehicle` interface (`state`, `limits`, `step`)."""

    def __init__(self, limits: VehicleConfig, p_ned_m: Arr, v_ned_mps: Arr | None = None) -> None:
        self.limits = limits
        self.state = VehicleState(
            np.asarray(p_ned_m, dtype=float).copy(),
            np.zeros(3) if v_ned_mps is None else np.asarray(v_ned_mps, dtype=float).copy(),
        )
        self.a_ned_mps2 = np.zeros(3)
        self._integral = np.zeros(3)
        self._a_hor_max = min(
            limits.accel_hor_max_mps2, GRAVITY_MPS2 * math.tan(math.radians(TILT_MAX_DEG))
        )

    def _setpoint_accel(self, u: Arr, v: Arr) -> tuple[Arr, bool]:
        a = (u - v) / self.limits.tau_s + KI_PER_S2 * self._integral
        hor = math.hypot(a[0], a[1])
        saturated = hor > self._a_hor_max or abs(a[2]) > self.limits.accel_vert_max_mps2
        if hor > self._a_hor_max:
            a[:2] *= self._a_hor_max / hor
        a[2] = min(max(a[2], -self.limits.accel_vert_max_mps2), self.limits.accel_vert_max_mps2)
        return a, saturated

    def step(
        self, u_ned_mps: Arr, dt_s: float, disturbance_accel_mps2: Arr | None = None
    ) -> VehicleState:
        """Advance by `dt_s` holding setpoint `u` (explicit Euler in sub-steps ≤ 2 ms)."""
        u = clip_setpoint(np.asarray(u_ned_mps, dtype=float), self.limits)
        dist = np.zeros(3) if disturbance_accel_mps2 is None else disturbance_accel_mps2
        n_sub = max(1, math.ceil(dt_s / 0.002))
        h = dt_s / n_sub
        p, v, a = self.state.p_ned_m.copy(), self.state.v_ned_mps.copy(), self.a_ned_mps2
        for _ in range(n_sub):
            a_sp, saturated = self._setpoint_accel(u, v)
            if not saturated:
                self._integral += h * (u - v)
            a = a + np.clip((a_sp - a) / TAU_ATT_S, -JERK_MAX_MPS3, JERK_MAX_MPS3) * h
            v_next = v + h * (a + dist)
            p = p + 0.5 * h * (v + v_next)
            v = v_next
        self.a_ned_mps2 = a
        self.state = VehicleState(p, v)
        return self.state
