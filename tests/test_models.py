import math

import numpy as np
import pytest

from companion.config import VehicleConfig
from companion.core.vehicle import (
    PointMassVehicle,
    effective_setpoint,
    predict_state,
    velocity_rate,
)
from sim_bridge import intruders as im


def test_lag_time_constant_when_unsaturated() -> None:
    lim = VehicleConfig(tau_s=0.4, accel_hor_max_mps2=30.0)
    veh = PointMassVehicle(lim, np.zeros(3))
    for _ in range(40):
        veh.step(np.array([1.0, 0.0, 0.0]), 0.01)
    assert veh.state.v_ned_mps[0] == pytest.approx(1 - math.exp(-1), abs=2e-3)


def test_acceleration_and_speed_limits() -> None:
    lim = VehicleConfig(tau_s=0.3, accel_hor_max_mps2=4.0, speed_hor_max_mps=10.0)
    a = velocity_rate(np.array([30.0, 40.0, 0.0]), np.zeros(3), lim)
    assert np.hypot(a[0], a[1]) == pytest.approx(4.0)
    assert a[1] / a[0] == pytest.approx(40 / 30)
    veh = PointMassVehicle(lim, np.zeros(3))
    for _ in range(500):
        veh.step(np.array([30.0, 40.0, 0.0]), 0.02)
    assert np.linalg.norm(veh.state.v_ned_mps) == pytest.approx(10.0, abs=1e-3)
    u = np.array([30.0, 0.0, 0.0])
    assert effective_setpoint(u, np.zeros(3), lim) == pytest.approx([0.3 * 4.0, 0.0, 0.0])


def test_a_state_is_flown_forward_under_the_setpoints_sent_since() -> None:
    """`predict_state`: the setpoint in force at the measurement and those sent after, each
    until the next, as the simulator's vehicle flies them (the same model); before the
    first known setpoint, and with none, constant velocity; a state newer than the tick
    (a clock step back) as it is."""
    veh = VehicleConfig(tau_s=0.3)
    p0, v0 = np.array([1.0, 2.0, -50.0]), np.array([4.0, -1.0, 0.5])
    u1, u2 = np.array([8.0, 0.0, 0.0]), np.array([0.0, 6.0, -1.0])
    truth = PointMassVehicle(veh, p0, v0)
    truth.step(u1, 0.012)
    truth.step(u2, 0.021)
    got = predict_state(p0, v0, 0.033, [(-0.008, u1), (0.012, u2)], veh)
    assert np.allclose(got.p_ned_m, truth.state.p_ned_m, atol=1e-9)
    assert np.allclose(got.v_ned_mps, truth.state.v_ned_mps, atol=1e-9)
    assert not np.allclose(got.v_ned_mps, v0, atol=0.1)  # it did change the velocity
    late = predict_state(p0, v0, 0.033, [(0.012, u2)], veh)
    after = PointMassVehicle(veh, p0 + v0 * 0.012, v0)
    after.step(u2, 0.021)
    assert np.allclose(late.p_ned_m, after.state.p_ned_m, atol=1e-9)
    none = predict_state(p0, v0, 0.033, [], veh)
    assert np.allclose(none.p_ned_m, p0 + v0 * 0.033) and np.array_equal(none.v_ned_mps, v0)
    early = predict_state(p0, v0, -0.01, [(-0.008, u1)], veh)  # a state from the future
    assert np.array_equal(early.p_ned_m, p0) and np.array_equal(early.v_ned_mps, v0)


def test_motion_models_deterministic_and_bounded() -> None:
    def run(seed: int) -> np.ndarray:
        m = im.RandomAccel(np.zeros(3), np.array([5.0, 0, 0]), 1.0, 2.0, 8.0, seed)
        out = []
        for _ in range(2000):
            m.step(0.05)
            out.append(m.v_ned_mps.copy())
        return np.array(out)

    a, b, c = run(4), run(4), run(5)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.max(np.linalg.norm(a, axis=1)) <= 8.0 + 1e-9
    assert np.max(np.linalg.norm(np.diff(a, axis=0), axis=1) / 0.05) <= 2.0 + 1e-6

    turn = im.Turning(np.array([0.0, 0.0, -10.0]), 50.0, 10.0)
    for _ in range(100):
        turn.step(0.1)
    assert np.linalg.norm(turn.p_ned_m[:2]) == pytest.approx(50.0)
    assert np.linalg.norm(turn.v_ned_mps) == pytest.approx(10.0)

    wp = im.Waypoints(np.array([[0.0, 0, 0], [100.0, 0, 0], [100.0, 100.0, 0]]), 10.0, loop=False)
    for _ in range(300):
        wp.step(0.1)
    assert np.linalg.norm(wp.p_ned_m - [100.0, 100.0, 0]) < 2.0


@pytest.mark.parametrize("angle", [180.0, 90.0, 45.0])
def test_encounter_geometry_meets_at_meet_time(angle: float) -> None:
    start, v_own = np.zeros(3), np.array([0.0, 10.0, 0.0])
    m = im.crossing(start, v_own, 8.0, 12.0, angle, lateral_offset_m=3.0)
    for _ in range(120):
        m.step(0.1)
    own = start + v_own * 12.0
    assert np.linalg.norm(m.p_ned_m - own) == pytest.approx(3.0, abs=1e-6)
    assert np.linalg.norm(m.v_ned_mps) == pytest.approx(8.0)
