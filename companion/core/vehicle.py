"""Point-mass multicopter with PX4-like velocity loop: first-order lag and limits.

Model (NED): ṗ = v,  v̇ = sat((clip(u) − v) / τ). `clip` limits the setpoint's horizontal
norm and vertical magnitude to the speed limits (PX4 clips setpoints the same way), `sat`
limits the horizontal acceleration norm and the vertical acceleration. The same functions
are used by the simulator (truth) and by the safety filter (its model of the vehicle).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.config import VehicleConfig

Vec = NDArray[np.float64]
Vec3 = tuple[float, float, float]


def _limit3(x: float, y: float, z: float, hor_max: float, vert_max: float) -> Vec3:
    """(x, y, z) with its horizontal norm ≤ hor_max and |z| ≤ vert_max (NaN stays NaN)."""
    hor = math.hypot(x, y)
    if hor > hor_max:
        k = hor_max / hor
        x, y = x * k, y * k
    return x, y, min(max(z, -vert_max), vert_max)


def _rate3(u: Vec3, v: Vec3, limits: VehicleConfig) -> Vec3:
    """v̇ as floats for setpoint u at velocity v (the one implementation of the model)."""
    ux, uy, uz = _limit3(u[0], u[1], u[2], limits.speed_hor_max_mps, limits.speed_vert_max_mps)
    k = 1.0 / limits.tau_s
    return _limit3(
        (ux - v[0]) * k,
        (uy - v[1]) * k,
        (uz - v[2]) * k,
        limits.accel_hor_max_mps2,
        limits.accel_vert_max_mps2,
    )


def _floats(vec: Vec | Sequence[float]) -> Vec3:
    x, y, z = vec.tolist() if isinstance(vec, np.ndarray) else (float(c) for c in vec)
    return float(x), float(y), float(z)


def clip_setpoint(u_ned_mps: Vec, limits: VehicleConfig) -> Vec:
    """Velocity setpoint (3,) limited to the vehicle's horizontal and vertical speed."""
    x, y, z = _floats(u_ned_mps)
    return np.array(_limit3(x, y, z, limits.speed_hor_max_mps, limits.speed_vert_max_mps))


def velocity_rate(u_ned_mps: Vec, v_ned_mps: Vec, limits: VehicleConfig) -> Vec:
    """v̇ (3,) in m/s² produced by setpoint `u` at velocity `v` (lag, then accel limits)."""
    return np.array(_rate3(_floats(u_ned_mps), _floats(v_ned_mps), limits))


def effective_setpoint(u_ned_mps: Vec, v_ned_mps: Vec, limits: VehicleConfig) -> Vec:
    """The setpoint an unsaturated lag would need to produce the same v̇ as `u`.

    u_eff = v + τ·v̇(u). Barrier rows are linear in u under the unsaturated lag, so checking
    them at u_eff checks the true (saturated) response to `u`.
    """
    v = _floats(v_ned_mps)
    a = _rate3(_floats(u_ned_mps), v, limits)
    tau = limits.tau_s
    return np.array((v[0] + tau * a[0], v[1] + tau * a[1], v[2] + tau * a[2]))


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
        n_sub = max(1, math.ceil(dt_s / (self.limits.tau_s / 20.0)))
        h = dt_s / n_sub
        u = _floats(u_ned_mps)
        px, py, pz = _floats(self.state.p_ned_m)
        vx, vy, vz = _floats(self.state.v_ned_mps)
        dx, dy, dz = (
            (0.0, 0.0, 0.0) if disturbance_accel_mps2 is None else _floats(disturbance_accel_mps2)
        )
        for _ in range(n_sub):  # midpoint (RK2) integration
            a1 = _rate3(u, (vx, vy, vz), self.limits)
            mid = (
                vx + 0.5 * h * (a1[0] + dx),
                vy + 0.5 * h * (a1[1] + dy),
                vz + 0.5 * h * (a1[2] + dz),
            )
            a2 = _rate3(u, mid, self.limits)
            nx, ny, nz = vx + h * (a2[0] + dx), vy + h * (a2[1] + dy), vz + h * (a2[2] + dz)
            px, py, pz = (
                px + 0.5 * h * (vx + nx),
                py + 0.5 * h * (vy + ny),
                pz + 0.5 * h * (vz + nz),
            )
            vx, vy, vz = nx, ny, nz
        self.state = VehicleState(np.array((px, py, pz)), np.array((vx, vy, vz)))
        return self.state


def predict_state(
    p_ned_m: Vec,
    v_ned_mps: Vec,
    age_s: float,
    held: Sequence[tuple[float, Vec]],
    limits: VehicleConfig,
) -> VehicleState:
    """The own state `age_s` after it was measured, by the model: each setpoint of `held`
    ((time after the measurement it took effect, s, ≤ 0 for the one in force then;
    setpoint), in time order) flown until the next, constant velocity where none is. The
    tick's neighbors are estimated at the tick's time; the state the rows read must be of
    that time too (a 30 Hz state on a 50 Hz tick is up to 33 ms old: 0.4 m at 12 m/s)."""
    p = np.asarray(p_ned_m, dtype=float)
    v = np.asarray(v_ned_mps, dtype=float)
    if age_s <= 0.0:
        return VehicleState(p, v)
    first = held[0][0] if held else age_s
    if first > 0.0:  # no setpoint known to be in force yet: constant velocity until one is
        p = p + v * min(first, age_s)
        if first >= age_s:
            return VehicleState(p, v)
    car = PointMassVehicle(limits, p, v)
    for i, (t0, u) in enumerate(held):
        t1 = held[i + 1][0] if i + 1 < len(held) else age_s
        t0, t1 = max(t0, 0.0), min(t1, age_s)
        if t1 > t0:
            car.step(u, t1 - t0)
    return car.state
