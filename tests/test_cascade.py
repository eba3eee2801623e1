"""The PX4-like cascaded vehicle: a second truth model that is not the companion's."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.config import VehicleConfig
from companion.core.vehicle import PointMassVehicle
from sim_bridge.cascade import JERK_MAX_MPS3, CascadeVehicle

LIM = VehicleConfig(tau_s=0.3)


def _fly(
    veh: CascadeVehicle | PointMassVehicle, u: NDArray[np.float64], t_s: float, dt: float = 0.01
) -> NDArray[np.float64]:
    out = []
    for _ in range(int(round(t_s / dt))):
        veh.step(u, dt)
        out.append(veh.state.v_ned_mps.copy())
    return np.array(out)


def test_small_step_is_slower_than_the_model_then_settles_without_error() -> None:
    u = np.array([1.0, 0.0, 0.0])
    casc = _fly(CascadeVehicle(LIM, np.zeros(3)), u, 6.0)
    lag = _fly(PointMassVehicle(LIM, np.zeros(3)), u, 6.0)
    rise = int(np.argmax(casc[:, 0] >= 1.0 - 1.0 / np.e))
    rise_lag = int(np.argmax(lag[:, 0] >= 1.0 - 1.0 / np.e))
    # Not the companion's model: the attitude lag delays the rise by ≥ 30 ms and the PI
    # overshoots (a first-order lag never does), then the integrator's slow mode settles.
    assert rise >= rise_lag + 3
    assert 1.01 < np.max(casc[:, 0]) < 1.1 and np.max(lag[:, 0]) <= 1.0
    assert abs(casc[-1, 0] - 1.0) < 0.03


def test_large_step_respects_acceleration_and_jerk_limits() -> None:
    veh = CascadeVehicle(LIM, np.zeros(3))
    dt = 0.01
    accels = []
    for _ in range(300):
        veh.step(np.array([12.0, 0.0, 3.0]), dt)
        accels.append(veh.a_ned_mps2.copy())
    a = np.array(accels)
    assert np.max(np.hypot(a[:, 0], a[:, 1])) <= LIM.accel_hor_max_mps2 + 1e-9
    assert np.max(np.abs(a[:, 2])) <= LIM.accel_vert_max_mps2 + 1e-9
    assert np.max(np.abs(np.diff(a, axis=0))) <= JERK_MAX_MPS3 * dt + 1e-9
    assert np.isclose(np.max(a[:, 0]), LIM.accel_hor_max_mps2, atol=1e-6)  # it saturates
    assert veh.state.v_ned_mps[0] <= LIM.speed_hor_max_mps + 0.5
