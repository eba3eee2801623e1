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

    def step(
        self, u_ned_mps: Arr, dt_s: float, disturbance_accel_mps2: Arr | None = None
    ) -> VehicleState:
        """Advance by `dt_s` holding setpoint `u` (explicit Euler in sub-steps ≤ 5 ms, on
        floats: the simulator calls this twice a tick)."""
        lim = self.limits
        ux, uy, uz = clip_setpoint(np.asarray(u_ned_mps, dtype=float), lim).tolist()
        dx, dy, dz = (
            (0.0, 0.0, 0.0)
            if disturbance_accel_mps2 is None
            else (float(c) for c in disturbance_accel_mps2)
        )
        px, py, pz = self.state.p_ned_m.tolist()
        vx, vy, vz = self.state.v_ned_mps.tolist()
        ax, ay, az = self.a_ned_mps2.tolist()
        ix, iy, iz = self._integral.tolist()
        kp, a_v, a_h = 1.0 / lim.tau_s, lim.accel_vert_max_mps2, self._a_hor_max
        n_sub = max(1, math.ceil(dt_s / 0.005))
        h = dt_s / n_sub
        jump = JERK_MAX_MPS3 * h  # the largest change of acceleration in one sub-step
        for _ in range(n_sub):
            ex, ey, ez = ux - vx, uy - vy, uz - vz
            sx, sy, sz = (
                kp * ex + KI_PER_S2 * ix,
                kp * ey + KI_PER_S2 * iy,
                kp * ez + KI_PER_S2 * iz,
            )
            hor = math.hypot(sx, sy)
            if hor > a_h or abs(sz) > a_v:  # saturated: the integrator holds (anti-windup)
                if hor > a_h:
                    sx, sy = sx * a_h / hor, sy * a_h / hor
                sz = min(max(sz, -a_v), a_v)
            else:
                ix, iy, iz = ix + h * ex, iy + h * ey, iz + h * ez
            k = h / TAU_ATT_S
            ax += min(max(k * (sx - ax), -jump), jump)
            ay += min(max(k * (sy - ay), -jump), jump)
            az += min(max(k * (sz - az), -jump), jump)
            nx, ny, nz = vx + h * (ax + dx), vy + h * (ay + dy), vz + h * (az + dz)
            px, py, pz = (
                px + 0.5 * h * (vx + nx),
                py + 0.5 * h * (vy + ny),
                pz + 0.5 * h * (vz + nz),
            )
            vx, vy, vz = nx, ny, nz
        self.a_ned_mps2 = np.array((ax, ay, az))
        self._integral = np.array((ix, iy, iz))
        self.state = VehicleState(np.array((px, py, pz)), np.array((vx, vy, vz)))
        return self.state
