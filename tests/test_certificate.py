"""The barrier as a certificate (docs/design.md §4.4-4.7, companion.core.barrier): satisfiable at
h = 0 under the stated assumptions, every command verified, no fallback that ignores the
rows, and no deadlock in symmetric conflicts (ground-truth separation in the closed loop)."""

import csv
import dataclasses
import functools
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.optimize import linprog

from companion.config import FilterConfig, load_config
from companion.core.barrier import (
    BarrierRows,
    NeighborEstimates,
    _escape_directions,
    _half_plane_rows,
    _rows,
    barrier_rows,
    class_k,
    floor_row,
    lag_part_rows,
    q_weights,
)
from companion.core.filter import VERIFY_TOL, Action, FilterResult, SafetyFilter
from companion.core.qp import QpProblem, QpSolution, QpStatus
from companion.core.vehicle import PointMassVehicle, effective_setpoint, velocity_rate
from companion.errors import ConfigError
from companion.logs.flightlog import iter_log
from sim_bridge.offline import run_closed_loop
from sim_bridge.scenario import parse_scenario
from tools.sitl import run_lockstep

Arr = NDArray[np.float64]
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
BUNDLED = {"default": FilterConfig(), **{
    p.stem: load_config(p).filter for p in sorted(CONFIGS.glob("*.toml"))
}}  # fmt: skip
FLIGHT = BUNDLED["companion"]
# Shield mode's takeover (daemon.takeover_delay_s) as the barrier's dead time.
BUNDLED["shield"] = dataclasses.replace(
    FLIGHT, barrier=dataclasses.replace(FLIGHT.barrier, reaction_delay_s=1.0)
)
# The flight configuration's rows in a crowd: its smaller planned deceleration.
assert FLIGHT.barrier.brake_accel_hor_crowded_mps2 is not None
BUNDLED["crowded"] = dataclasses.replace(
    FLIGHT,
    barrier=dataclasses.replace(
        FLIGHT.barrier,
        brake_accel_hor_mps2=FLIGHT.barrier.brake_accel_hor_crowded_mps2,
        brake_accel_hor_crowded_mps2=None,
    ),
)


def _slow(cfg: FilterConfig) -> Any:
    """The vehicle as the filter checks a command's response: the slowest lag it covers,
    stretched by the command's hold (`VehicleConfig.tau_slow_s`)."""
    return cfg.vehicle.at_slowest()


def _escape(cfg: FilterConfig, directions: int) -> FilterConfig:
    return dataclasses.replace(
        cfg, barrier=dataclasses.replace(cfg.barrier, escape_directions=directions)
    )


ESCAPE = _escape(FLIGHT, 16)  # the flight configuration with sideways escape
# ... with its lag known exactly (no interval of time constants) and the command acting at
# once (no hold): the rows' ḣ is exact there.
EXACT_LAG = dataclasses.replace(
    ESCAPE,
    vehicle=dataclasses.replace(ESCAPE.vehicle, tau_min_s=None, tau_max_s=None, hold_s=0.0),
)


def _lp_max(filt: SafetyFilter, v: Arr, c: Arr) -> float:
    """max c·u over the filter's admissible set U(v) (speed ∩ acceleration limits)."""
    G, lo, hi, u_lo, u_hi = filt.limit_rows(v)
    G = G[:, :3]  # the columns of u (the fourth is the slack)
    res = linprog(
        -c,
        A_ub=np.vstack([G, -G]),
        b_ub=np.concatenate([hi, -lo]),
        bounds=list(zip(u_lo, u_hi, strict=True)),
        method="highs",
    )
    assert res.status == 0, res.message
    return float(-res.fun)


def _at_h_zero(
    cfg: FilterConfig, v: Arr, direction: Arr, v_hat: Arr, b_m: float, b_dot_mps: float
) -> tuple[Arr, NeighborEstimates]:
    """Own p = 0 and a constant-velocity estimate placed so that h = 0 exactly."""
    bar = cfg.barrier
    qw = q_weights(bar)
    unit = direction / math.sqrt(float(np.sum(qw * direction**2)))  # ‖unit‖_Q = 1
    n = qw * unit
    s = bar.bound_scale
    closing = -float(n @ (v - v_hat)) + s * b_dot_mps
    c_pos = max(closing, 0.0)
    beta = (cfg.vehicle.tau_s + bar.reaction_delay_s) * c_pos + c_pos**2 / (
        2 * bar.brake_accel_mps2
    )
    rho = bar.r_h_m + s * b_m + beta
    p_hat = -rho * unit
    est = NeighborEstimates.constant_velocity(
        p_hat[None, :], v_hat[None, :], [b_m], [b_dot_mps], [bar.neighbor_accel_max_mps2]
    )
    return n, est


def _unit(az: float, el: float) -> Arr:
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


# Own velocity (azimuth, share of the speed limit, vertical share), the neighbor estimate's
# velocity (azimuth, elevation, share of our speed limit), b (× r_h) and ḃ above ε_v (× a_max).
_MOTION = st.tuples(
    st.floats(-math.pi, math.pi), st.floats(0.0, 1.0), st.floats(-1.0, 1.0),
    st.floats(-math.pi, math.pi), st.floats(-0.3, 0.3), st.floats(0.0, 1.5),
    st.floats(0.0, 3.0), st.floats(0.0, 3.0),
)  # fmt: skip


def _motion(cfg: FilterConfig, m: tuple[float, ...]) -> tuple[Arr, Arr, float, float]:
    """(v, v̂, b, ḃ) from a `_MOTION` draw: v inside the speed octagon."""
    veh, bar = cfg.vehicle, cfg.barrier
    v_az, v_frac, vz_frac, nb_az, nb_el, nb_frac, b_frac, b_dot_frac = m
    v_max = veh.speed_hor_max_mps * math.cos(math.pi / 8)
    v = np.array(
        [v_frac * v_max * math.cos(v_az), v_frac * v_max * math.sin(v_az), 0.0]
    ) + np.array([0.0, 0.0, vz_frac * veh.speed_vert_max_mps])
    v_hat = nb_frac * veh.speed_hor_max_mps * _unit(nb_az, nb_el)
    b_dot = bar.velocity_error_mps + b_dot_frac * bar.neighbor_accel_max_mps2
    return v, v_hat, b_frac * bar.r_h_m, b_dot


def _satisfiable_at_zero(
    cfg: FilterConfig, v: Arr, n: Arr, need_mps2: float, est: NeighborEstimates
) -> None:
    """Where the row's h is 0 and (A4) leaves τ·need_mps2 along n: max over u ∈ U(v) of
    (coef·u − rhs) ≥ 0 (an LP)."""
    veh, bar = cfg.vehicle, cfg.barrier
    rows = barrier_rows(np.zeros(3), v, est, bar, veh)
    assume(abs(rows.h[0]) <= 1e-9 * (1 + bar.r_h_m))  # this candidate is the row
    filt = SafetyFilter(cfg)
    assume(_lp_max(filt, v, n) - float(n @ v) >= veh.tau_slow_s * need_mps2)  # (A4), slowest lag
    assert _lp_max(filt, v, rows.coef[0]) - float(rows.rhs[0]) >= -1e-9


@pytest.mark.parametrize("name", sorted(BUNDLED))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(az=st.floats(-math.pi, math.pi), el=st.floats(-math.pi / 2, math.pi / 2), m=_MOTION)
def test_some_admissible_command_satisfies_the_row_at_h_zero(
    name: str, az: float, el: float, m: tuple[float, ...]
) -> None:
    """Satisfiability (finding 1): for random states and neighbor motions placed on h = 0
    of the 3-D ball, max over u ∈ U(v) of (coef·u − rhs) ≥ 0 under assumption (A4); the
    configuration check guarantees (A5). Where a candidate has the larger h (≥ 0), the
    next test covers it."""
    cfg = BUNDLED[name]
    bar = cfg.barrier
    v, v_hat, b, b_dot = _motion(cfg, m)
    n, est = _at_h_zero(cfg, v, _unit(az, el), v_hat, b, b_dot)
    rows = barrier_rows(np.zeros(3), v, est, bar, cfg.vehicle)
    assert rows.h[0] >= -1e-9 * (1 + bar.r_h_m)  # the ball's h = 0, a candidate's ≥ 0
    need = bar.brake_accel_mps2 + bar.bound_scale * bar.neighbor_accel_max_mps2
    _satisfiable_at_zero(cfg, v, n, need, est)


@pytest.mark.parametrize("name", sorted(BUNDLED))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    az=st.floats(-math.pi, math.pi),
    dz_frac=st.floats(-3.0, 3.0),
    vert_frac=st.floats(0.0, 10.0),
    m=_MOTION,
)
def test_the_horizontal_candidate_is_satisfiable_at_h_zero(
    name: str, az: float, dz_frac: float, vert_frac: float, m: tuple[float, ...]
) -> None:
    """A neighbor dz_frac r_h above or below, its bound b + b_v with b_v vertical only
    (pressure altitude; 0 included), placed so that its horizontal-separation candidate is 0
    and the larger: some u ∈ U(v) satisfies the row under (A4) with s = 1 and a_b,h along
    the horizontal n."""
    cfg = BUNDLED[name]
    veh, bar = cfg.vehicle, cfg.barrier
    assume(bar.form == "distance" and bar.lag_model)
    v, v_hat, b, b_dot = _motion(cfg, m)
    vert = vert_frac * bar.r_h_m
    n = _unit(az, 0.0)
    c_pos = max(-float(n @ (v - v_hat)) + b_dot, 0.0)
    rho = (
        bar.r_h_m
        + b
        + (veh.tau_s + bar.reaction_delay_s) * c_pos
        + c_pos**2 / (2 * bar.brake_hor_mps2)
    )
    p_hat = -rho * n + np.array([0.0, 0.0, dz_frac * bar.r_h_m])
    est = NeighborEstimates(
        p_hat[None, :], v_hat[None, :], np.array([b + vert]), np.array([b_dot]),
        np.array([bar.neighbor_accel_max_mps2]), np.zeros((1, 3)), np.array([vert]),
    )  # fmt: skip
    assert barrier_rows(np.zeros(3), v, est, bar, veh).h[0] >= -1e-9 * (1 + bar.r_h_m)
    _satisfiable_at_zero(cfg, v, n, bar.brake_hor_mps2 + bar.neighbor_accel_max_mps2, est)


@pytest.mark.parametrize("closing", [2.0, 6.0, 10.0, 14.0, 18.0, 22.0])
def test_head_on_on_the_boundary_is_filtered_not_softened(closing: float) -> None:
    """Finding 1 as a flight: the flight configuration, a head-on at h = 0 with the bound an
    estimator reports (15 m, growing at ε_v + a_max·age): a verified FILTER, not SOFTENED."""
    v = np.array([8.0, 0.0, 0.0])
    b_dot = FLIGHT.barrier.velocity_error_mps + FLIGHT.barrier.neighbor_accel_max_mps2 * 0.4
    v_hat = np.array([8.0 + b_dot - closing, 0.0, 0.0])
    _, est = _at_h_zero(FLIGHT, v, np.array([-1.0, 0.0, 0.0]), v_hat, 15.0, b_dot)
    res = SafetyFilter(FLIGHT).step(np.zeros(3), v, v, est, np.array([500.0, 0.0, 0.0]))
    assert res.action is Action.FILTER, res.reason
    assert res.violation_mps <= VERIFY_TOL * 10


def test_config_refuses_an_invalid_barrier_and_names_the_keys() -> None:
    """brake 3 + a_max 3 (the old flight configuration) exceed the 3 m/s² the vehicle always
    delivers (vertical limit): refused, naming every key involved."""
    with pytest.raises(ConfigError) as err:
        FilterConfig(
            barrier=FLIGHT.barrier.__class__(brake_accel_mps2=3.0, neighbor_accel_max_mps2=3.0),
            vehicle=FLIGHT.vehicle,
        )
    for key in (
        "barrier.brake_accel_mps2",
        "barrier.neighbor_accel_max_mps2",
        "vehicle.accel_hor_max_mps2",
        "vehicle.accel_vert_max_mps2",
    ):
        assert key in str(err.value)
    # The horizontal candidate brakes at its own rate, bounded by the horizontal limit only:
    # 3.2 + 1.5 > 5 cos 22.5° = 4.62.
    bar = FLIGHT.barrier.__class__(brake_accel_hor_mps2=3.2, neighbor_accel_max_mps2=1.5)
    with pytest.raises(ConfigError) as err:
        FilterConfig(barrier=dataclasses.replace(bar, brake_accel_mps2=1.5), vehicle=FLIGHT.vehicle)
    for key in (
        "barrier.brake_accel_hor_mps2",
        "barrier.neighbor_accel_max_mps2",
        "vehicle.accel_hor_max_mps2",
    ):
        assert key in str(err.value)
    ok = dataclasses.replace(bar, brake_accel_mps2=1.5, brake_accel_hor_mps2=3.1)
    assert FilterConfig(barrier=ok, vehicle=FLIGHT.vehicle).barrier.brake_hor_mps2 == 3.1


def test_a_lag_interval_that_excludes_the_planned_lag_is_refused() -> None:
    """The certificate's interval of time constants must hold the one the standoff plans
    with: otherwise refused, naming the keys."""
    with pytest.raises(ConfigError) as err:
        dataclasses.replace(FLIGHT.vehicle, tau_min_s=0.35)
    for key in ("vehicle.tau_min_s", "vehicle.tau_s", "vehicle.tau_max_s"):
        assert key in str(err.value)
    with pytest.raises(ConfigError):
        dataclasses.replace(FLIGHT.vehicle, tau_max_s=0.25)


def _independent_violation(
    cfg: FilterConfig, p: Arr, v: Arr, u: Arr, est: NeighborEstimates, u_ref: Arr | None
) -> float:
    """max(rhs − coef·u_eff)₊ over every valid neighbor row and the floor row, if any, each
    neighbor's row the certifying candidate that `u_ref` (as the rows see it) violates least
    (None: the largest h's)."""
    veh = cfg.vehicle
    rows = barrier_rows(p, v, est, cfg.barrier, veh, u_ref)
    coef, rhs = rows.coef[rows.valid], rows.rhs[rows.valid]
    if cfg.barrier.floor_alt_m is not None:
        f_coef, f_rhs, _ = floor_row(p, v, cfg.barrier, veh)
        coef, rhs = np.vstack([coef, f_coef]), np.append(rhs, f_rhs)
    parts = lag_part_rows(coef, rhs, v, veh)
    coef, rhs = np.vstack([coef, parts.coef]), np.append(rhs, parts.rhs)
    gap = rhs - coef @ effective_setpoint(u, v, _slow(cfg))
    return max(float(np.max(gap)), 0.0) if gap.size else 0.0


def _check_leaving_command(
    cfg: FilterConfig, p: Arr, v: Arr, est: NeighborEstimates, res: FilterResult
) -> None:
    u = res.u_ned_mps
    assert np.all(np.isfinite(u))
    assert math.hypot(u[0], u[1]) <= cfg.vehicle.speed_hor_max_mps + 1e-9
    assert abs(u[2]) <= cfg.vehicle.speed_vert_max_mps + 1e-9
    # The rows the filter chose for its nominal (with sideways escape the least intrusive
    # certifying candidates, else the largest h's).
    u_ref = (
        effective_setpoint(res.u_nom_ned_mps, v, _slow(cfg))
        if cfg.barrier.escape_directions
        else None
    )
    chosen = _independent_violation(cfg, p, v, u, est, u_ref)
    assert res.violation_mps == pytest.approx(chosen, abs=1e-9)
    if res.action in (Action.PASS, Action.FILTER):
        rows = barrier_rows(p, v, est, cfg.barrier, cfg.vehicle)
        tol = VERIFY_TOL * (1 + float(np.max(np.abs(rows.rhs), initial=0)))
        assert res.violation_mps <= tol
        # Whatever the choice: per neighbor, some candidate that certifies holds at u.
        u_eff = effective_setpoint(u, v, _slow(cfg))
        assert _independent_violation(cfg, p, v, u, est, u_eff) <= tol
    if res.action is Action.PASS:
        assert np.all(res.h[res.valid] >= 0.0) and res.valid.all()


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 6),
    seed=st.integers(0, 2**31 - 1),
    speed=st.floats(0.0, 20.0),
)
@pytest.mark.parametrize("escape", [0, 16])
def test_every_command_that_leaves_is_verified(
    escape: int, n: int, seed: int, speed: float
) -> None:
    """Random states, some above the speed limit and inside the volume: whatever the action,
    the command is finite, within limits, and its recorded violation is the true one; PASS
    and FILTER violate nothing."""
    rng = np.random.default_rng(seed)
    p = np.zeros(3)
    v = np.array([speed, rng.uniform(-3, 3), rng.uniform(-2, 2)])
    r = rng.uniform(0.0, 120.0, n)
    th = rng.uniform(-1.0, 1.0, n)
    est = NeighborEstimates.constant_velocity(
        np.stack([r * np.cos(th), r * np.sin(th), rng.uniform(-5, 5, n)], axis=1),
        rng.uniform(-12, 12, (n, 3)) * np.array([1.0, 1.0, 0.1]),
        rng.uniform(0, 20, n),
        rng.uniform(0, 3, n),
        np.full(n, FLIGHT.barrier.neighbor_accel_max_mps2),
    )
    cfg = _escape(FLIGHT, escape)
    res = SafetyFilter(cfg).step(p, v, np.array([8.0, 0.0, 0.0]), est, np.array([500.0, 0, 0]))
    _check_leaving_command(cfg, p, v, est, res)


def test_coincidence_never_passes_with_h_below_zero() -> None:
    """Finding 4: our own transponder's echo (ρ = 1e-4 m, 5 m/s lateral relative velocity)
    gave PASS at h = −25; now the filter acts and says how much it cannot meet."""
    p, v = np.zeros(3), np.array([3.0, 5.0, 0.0])
    est = NeighborEstimates.exact(np.array([[1e-4, 0.0, 0.0]]), np.zeros((1, 3)), 1.5)
    res = SafetyFilter(FLIGHT).step(p, v, v, est)
    assert res.h[0] < 0 and res.action is not Action.PASS
    _check_leaving_command(FLIGHT, p, v, est, res)


class _MaxIter:
    """A backend that never converges (piqp's MAX_ITER_REACHED with a garbage x)."""

    name = "piqp"

    def solve(self, qp: QpProblem) -> QpSolution:
        return QpSolution(np.full(qp.c.shape, 1e6), QpStatus.MAX_ITER, 60, 1.0)


def test_forced_max_iter_falls_back_to_a_verified_softened_command() -> None:
    v = np.array([8.0, 0.0, 0.0])
    _, est = _at_h_zero(FLIGHT, v, np.array([-1.0, 0.0, 0.0]), np.array([-6.0, 0, 0]), 15.0, 1.6)
    res = SafetyFilter(FLIGHT, backend=_MaxIter()).step(np.zeros(3), v, v, est)
    assert res.action is Action.SOFTENED and res.qp_status is QpStatus.MAX_ITER
    assert res.soft_status is QpStatus.SOLVED
    _check_leaving_command(FLIGHT, np.zeros(3), v, est, res)
    assert res.violation_mps < 1e-3  # a solvable row: the softened command meets it


def test_above_the_speed_limit_the_softened_problem_stays_feasible() -> None:
    """Finding 5: at 20 m/s (wind) the speed and acceleration octagons were disjoint, both
    QPs infeasible and the vehicle braked with u = 0, ignoring every row."""
    filt = SafetyFilter(FLIGHT)
    v = np.array([20.0, 0.0, 4.5])
    _, lo, hi, u_lo, u_hi = filt.limit_rows(v)
    assert np.all(lo <= hi) and np.all(u_lo <= u_hi)
    est = NeighborEstimates.exact(np.array([[150.0, 30.0, 0.0]]), np.array([[-5.0, 0.0, 0.0]]), 1.5)
    res = filt.step(np.zeros(3), v, v, est, np.array([500.0, 0.0, 0.0]))
    assert res.action in (Action.FILTER, Action.SOFTENED), res.reason
    assert res.qp_status is QpStatus.SOLVED or res.soft_status is QpStatus.SOLVED
    _check_leaving_command(FLIGHT, np.zeros(3), v, est, res)


def test_a_non_finite_estimate_is_never_passed_over() -> None:
    """Finding 6: a NaN estimate was dropped and the tick could PASS; now the nominal becomes
    a stop, filtered against the neighbors that are known."""
    v = np.array([8.0, 0.0, 0.0])
    est = NeighborEstimates.exact(
        np.array([[np.nan, 0.0, 0.0], [3000.0, 0.0, 0.0]]), np.zeros((2, 3)), 1.5
    )
    res = SafetyFilter(FLIGHT).step(np.zeros(3), v, v, est)
    assert res.action is not Action.PASS and "non-finite" in res.reason
    assert res.valid.tolist() == [False, True]
    # The stop as fast as the slowest modelled lag delivers it (the interval's, stretched by
    # the hold): v − τ_slow A cos 22.5° along v. We are below the floor (p_d = 0) and do not
    # descend: its row (held command, c = 0) binds at u_d = 0, met to the solver's accuracy.
    decel = FLIGHT.vehicle.tau_slow_s * FLIGHT.vehicle.accel_hor_max_mps2 * math.cos(math.pi / 8)
    assert res.u_ned_mps[:2] == pytest.approx([8.0 - decel, 0.0], abs=1e-5)
    assert -1e-4 <= res.u_ned_mps[2] <= 1e-6
    _check_leaving_command(FLIGHT, np.zeros(3), v, est.select(np.array([1])), res)


def test_a_solved_command_that_fails_verification_is_not_sent_as_filter() -> None:
    """A backend that reports SOLVED with an x violating the rows: the filter catches it."""

    class _Liar:
        name = "piqp"

        def solve(self, qp: QpProblem) -> QpSolution:
            x = np.zeros(qp.c.shape)
            x[0] = 12.0 * math.cos(math.pi / 8)  # full speed into the neighbor
            return QpSolution(x, QpStatus.SOLVED, 1, 1.0)

    # At a_b,h = a_b the 3-D ball's h = 0 is the largest (at the flight configuration's
    # 3.0 the horizontal candidate's h > 0 there allows full speed).
    cfg = BUNDLED["crowded"]
    v = np.array([8.0, 0.0, 0.0])
    _, est = _at_h_zero(cfg, v, np.array([-1.0, 0.0, 0.0]), np.array([-6.0, 0, 0]), 15.0, 1.6)
    res = SafetyFilter(cfg, backend=_Liar()).step(np.zeros(3), v, v, est)
    assert res.action is Action.SOFTENED and "violates" in res.reason
    _check_leaving_command(cfg, np.zeros(3), v, est, res)


def _scenario(name: str, intruders: list[dict[str, object]]) -> object:
    return parse_scenario(
        {
            "name": name,
            "duration_s": 120.0,
            "own": {"start_ned_m": [0, 0, -50], "goal_ned_m": [400, 0, -50]},
            "intruder": intruders,
        }
    )


def _static(ident: str, north: float, east: float) -> dict[str, object]:
    return {
        "id": ident,
        "icao": 0xABC000 + len(ident) + int(east + 100),
        "motion": {"kind": "straight", "p0_ned_m": [north, east, -50], "v_ned_mps": [0, 0, 0]},
    }


@pytest.mark.parametrize(
    "case",
    [
        [_static("hover", 200.0, 0.0)],
        [
            {
                "id": "X",
                "icao": 0xABC123,
                "motion": {
                    "kind": "head_on",
                    "speed_mps": 6.0,
                    "meet_time_s": 20.0,
                    "own_speed_mps": 8.0,
                    "lateral_offset_m": 0.0,
                },
            }
        ],
        [_static("left", 200.0, -9.0), _static("right", 200.0, 9.0)],
    ],
    ids=["static-on-path", "head-on-zero-offset", "symmetric-pinch"],
)
def test_symmetric_conflicts_reach_the_goal_clear(case: list[dict[str, object]]) -> None:
    """Finding 7: a neighbor hovering exactly on the path stopped the vehicle for ever. With
    the pass-to-the-right tie-break the vehicle reaches the goal, ground truth ≥ r_min."""
    s = run_closed_loop(_scenario("deadlock", case), FLIGHT).summary()  # type: ignore[arg-type]
    assert s["reached_goal"], s["actions"]
    # 400 m at 8 m/s is 50 s; without the tie-break: 105 s, 96 s and never (measured).
    assert s["time_to_goal_s"] <= 60.0
    assert s["violations"] == 0
    assert s["min_true_separation_m"] >= FLIGHT.barrier.r_h_m


@settings(max_examples=100, deadline=None)
@given(descent=st.floats(0.01, 3.0), vn=st.floats(-10.0, 10.0))
def test_floor_row_is_satisfiable_at_h_zero(descent: float, vn: float) -> None:
    """The floor barrier is a valid CBF too: at h = 0, descending at any speed the vehicle
    can fly, some admissible command satisfies it (a_b ≤ accel_vert_max)."""
    bar, veh = FLIGHT.barrier, FLIGHT.vehicle
    assert bar.floor_alt_m is not None
    beta = veh.tau_s * descent + descent**2 / (2 * bar.brake_accel_mps2)
    p = np.array([0.0, 0.0, -(bar.floor_alt_m + beta)])
    v = np.array([vn, 0.0, descent])
    coef, rhs, h = floor_row(p, v, bar, veh)
    assert h == pytest.approx(0.0, abs=1e-9)
    assert _lp_max(SafetyFilter(FLIGHT), v, coef) - rhs >= -1e-9


def test_escaping_a_descending_neighbor_never_goes_through_the_floor() -> None:
    """Found by the campaign: a neighbor descending through our altitude pushed the vehicle
    down until it landed. With the floor row it escapes sideways and stays above the floor
    (ground truth), clear of the neighbor."""
    bar = FLIGHT.barrier
    assert bar.floor_alt_m is not None
    sc = parse_scenario(
        {
            "name": "descending",
            "duration_s": 90.0,
            "own": {"start_ned_m": [0, 0, -14], "goal_ned_m": [400, 0, -14]},
            "intruder": [
                {
                    "id": "D",
                    "icao": 0xABCDEF,
                    "motion": {
                        "kind": "straight",
                        "p0_ned_m": [250.0, 0.0, -60.0],
                        "v_ned_mps": [-6.0, 0.0, 2.0],
                    },
                }
            ],
        }
    )
    rec = run_closed_loop(sc, FLIGHT)
    s = rec.summary()
    assert s["violations"] == 0 and s["min_true_separation_m"] >= bar.r_h_m
    assert float(np.max(rec.p_own_ned_m[:, 2])) <= -bar.floor_alt_m + 1e-6
    assert s["reached_goal"]


def _half_plane(
    cfg: FilterConfig, p: Arr, v: Arr, est: NeighborEstimates, j: int
) -> tuple[Arr, float, float]:
    """(coef, rhs, h) of escape direction j's half-plane candidate for the one ball of `est`."""
    bar = cfg.barrier
    dirs = _escape_directions(bar.escape_directions)
    valid = np.ones(est.n, dtype=bool)
    rows = _half_plane_rows(p, v, est, est.bound_m, valid, bar, cfg.vehicle, dirs)
    return rows.coef[j], float(rows.rhs[j]), float(rows.h[j])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(j=st.integers(0, 15), side=st.floats(-60.0, 60.0), m=_MOTION)
def test_the_sideways_candidate_is_satisfiable_at_h_zero(
    j: int, side: float, m: tuple[float, ...]
) -> None:
    """The half-plane candidates (sideways escape) of the flight configuration with
    `escape_directions = 16`: a neighbor placed anywhere along the line that puts direction
    j's h at 0, with any motion and bound: some u ∈ U(v) satisfies the row under (A4) along
    that direction, τ(a_b,h + a_max)."""
    cfg = ESCAPE
    veh, bar = cfg.vehicle, cfg.barrier
    assert bar.escape_directions == 16
    v, v_hat, b, b_dot = _motion(cfg, m)
    mdir = _escape_directions(bar.escape_directions)[j]
    c_pos = max(b_dot - float(mdir @ (v - v_hat)), 0.0)
    sigma = (
        bar.r_h_m
        + b
        + (veh.tau_s + bar.reaction_delay_s) * c_pos
        + c_pos**2 / (2 * bar.brake_hor_mps2)
    )
    across = np.array([-mdir[1], mdir[0], 0.0])
    p_hat = -sigma * mdir + side * across + np.array([0.0, 0.0, 5.0])
    est = NeighborEstimates.constant_velocity(
        p_hat[None, :], v_hat[None, :], [b], [b_dot], [bar.neighbor_accel_max_mps2]
    )
    coef, rhs, h = _half_plane(cfg, np.zeros(3), v, est, j)
    assert abs(h) <= 1e-9 * (1 + sigma)
    filt = SafetyFilter(cfg)
    need = bar.brake_hor_mps2 + bar.neighbor_accel_max_mps2
    assume(_lp_max(filt, v, mdir) - float(mdir @ v) >= veh.tau_slow_s * need)  # (A4) along m
    assert _lp_max(filt, v, coef) - rhs >= -1e-9


def _half_plane_along(
    s: float, u: Arr, own: tuple[Arr, Arr], nb: tuple[Arr, Arr], b: tuple[float, ...], j: int
) -> float:
    """Direction j's half-plane h after s seconds of the lagged motion u starts, the estimate
    at constant velocity and the bound b(s) = b + ḃ s + ½ b̈ s²."""
    (p, v), (p_hat, v_hat) = own, nb
    v_dot = (u - v) / EXACT_LAG.vehicle.tau_s
    est = NeighborEstimates.constant_velocity(
        (p_hat + s * v_hat)[None, :], v_hat[None, :],
        [b[0] + s * b[1] + 0.5 * b[2] * s * s], [b[1] + s * b[2]], [b[2]],
    )  # fmt: skip
    return _half_plane(EXACT_LAG, p + s * v + 0.5 * s * s * v_dot, v + s * v_dot, est, j)[2]


def test_a_half_plane_counts_the_hidden_latency_along_its_normal_only() -> None:
    """Where the bound states its hidden-latency part L = δt v̂ (the error lies on the
    segment ±L inside a ball of b − ‖L‖), the half-plane along m is certified against
    b − ‖L‖ + |m·L|: h rises by ‖L‖ − |m·L| (nothing along the velocity, all of it across
    it), the row is unchanged but for that h, and h ≥ 0 still keeps every point of the
    error set r_h + β beyond the line (its worst point, sampled)."""
    cfg = ESCAPE
    bar = cfg.barrier
    p, v = np.zeros(3), np.array([4.0, 0.0, 0.0])
    p_hat, v_hat = np.array([-30.0, -45.0, 0.0]), np.array([8.0, 6.0, 0.0])
    lat = 0.5 * v_hat  # δt = 0.5 s (ADS-B tslc's hidden half-second)
    b, b_dot = 9.0 + float(np.linalg.norm(lat)), 2.0
    iso = NeighborEstimates.constant_velocity(
        p_hat[None, :], v_hat[None, :], [b], [b_dot], [bar.neighbor_accel_max_mps2]
    )
    along = dataclasses.replace(iso, latency_ned_m=lat[None, :])
    dirs = _escape_directions(bar.escape_directions)
    ring = np.stack([np.cos(np.linspace(0, 2 * np.pi, 73)), np.sin(np.linspace(0, 2 * np.pi, 73)),
                     np.zeros(73)], axis=1)  # fmt: skip
    errors = np.concatenate([(b - 5.0) * ring + t * lat for t in (-1.0, 1.0)])
    for j, m in enumerate(dirs):
        c_iso, r_iso, h_iso = _half_plane(cfg, p, v, iso, j)
        c_lat, r_lat, h_lat = _half_plane(cfg, p, v, along, j)
        if not math.isfinite(h_iso):
            assert h_lat == h_iso  # a line through or beyond the neighbor stays out
            continue
        gain = float(np.linalg.norm(lat) - abs(m @ lat))
        assert h_lat - h_iso == pytest.approx(gain, abs=1e-9)
        np.testing.assert_array_equal(c_lat, c_iso)
        if np.any(c_lat):  # closing: the row differs by the α h term alone
            d_gamma = float(class_k(np.array(h_lat), bar) - class_k(np.array(h_iso), bar))
            scale = (r_iso - r_lat) / d_gamma if gain > 1e-9 else 0.0
            assert gain < 1e-9 or 0.0 < scale <= 1.0
        c_pos = max(b_dot - float(m @ (v - v_hat)), 0.0)
        beta = (cfg.vehicle.tau_s + bar.reaction_delay_s) * c_pos + c_pos**2 / (
            2 * bar.brake_hor_mps2
        )
        worst = float(np.min(m @ (p - (p_hat + errors)).T))  # the error set's nearest point
        assert worst >= h_lat + bar.r_h_m + beta - 1e-9


def test_the_sideways_row_is_exact_hdot_along_worst_case_motion() -> None:
    """coef·u − rhs = λ(ḣ + α h), one λ > 0 for every u, for the half-plane candidates: ḣ
    by central differences along the lagged motion u starts, the estimate at constant
    velocity and the bound growing at ḃ, b̈ (nothing counted twice), with the lag known
    exactly (the interval of time constants: the next test)."""
    cfg = EXACT_LAG
    rng = np.random.default_rng(7)
    checked = 0
    while checked < 40:
        j = int(rng.integers(16))
        p, v = rng.normal(0, 20, 3), rng.normal(0, 4, 3)
        p_hat, v_hat = p + rng.normal(0, 40, 3), rng.normal(0, 4, 3)
        b = (float(rng.uniform(0, 20)), float(rng.uniform(0, 3)), 1.5)

        est0 = NeighborEstimates.constant_velocity(
            p_hat[None, :], v_hat[None, :], [b[0]], [b[1]], [b[2]]
        )
        coef, rhs, h0 = _half_plane(cfg, p, v, est0, j)
        if not np.any(coef):
            continue  # opening: the row is empty and h cannot fall
        ratios = []
        for _ in range(4):
            u = rng.normal(0, 5, 3)
            eps = 1e-5
            h_dot = (
                _half_plane_along(eps, u, (p, v), (p_hat, v_hat), b, j)
                - _half_plane_along(-eps, u, (p, v), (p_hat, v_hat), b, j)
            ) / (2 * eps)
            ratios.append(
                float(coef @ u - rhs) / (h_dot + float(class_k(np.array(h0), cfg.barrier)))
            )
        assert min(ratios) > 0
        assert float(np.ptp(ratios)) < 1e-4 * max(1.0, abs(float(np.mean(ratios))))
        assert coef[2] == 0.0  # the vertical command stays free
        checked += 1


def _ball_row(
    cfg: FilterConfig, p: Arr, v: Arr, nb: tuple[Arr, Arr], b: tuple[float, ...]
) -> BarrierRows:
    """The 3-D ball candidate's row for one constant-velocity estimate (no other candidate)."""
    bar = cfg.barrier
    return _rows(
        p, v, nb[0][None, :], nb[1][None, :], np.zeros((1, 3)), np.array([b[0]]),
        np.array([b[1]]), np.array([b[2]]), bar, cfg.vehicle, q_weights(bar),
        bar.bound_scale, bar.brake_accel_mps2,
    )  # fmt: skip


def _worst_hdot_over_lags(
    cfg: FilterConfig, lags_s: tuple[float, float], rng: np.random.Generator, j: int | None
) -> float:
    """Over random states, the most negative ḣ + γ(h) of a candidate (the 3-D ball, or
    half-plane j) at a command on its row's boundary (and its part rows), flown by a
    vehicle whose true time constant is either of `lags_s` (saturated response, the limits
    of the configuration): what the row promises for those lags, by central differences
    along the true motion, the estimate at constant velocity and the bound growing at ḃ, b̈."""
    veh = cfg.vehicle
    worst, checked = math.inf, 0
    while checked < 60:
        p, v = rng.normal(0, 20, 3), rng.normal(0, 4, 3) * np.array([1.0, 1.0, 0.3])
        nb = (p + rng.normal(0, 40, 3), rng.normal(0, 4, 3))
        b = (float(rng.uniform(0, 20)), float(rng.uniform(0, 3)), 1.5)

        def row(
            s: float, v_dot: Arr, p: Arr = p, v: Arr = v, nb: tuple[Arr, Arr] = nb, b: Any = b
        ) -> tuple[Arr, float, float]:
            ps, vs = p + s * v + 0.5 * s * s * v_dot, v + s * v_dot
            nbs = (nb[0] + s * nb[1], nb[1])
            bs = (b[0] + s * b[1] + 0.5 * b[2] * s * s, b[1] + s * b[2], b[2])
            if j is None:
                r = _ball_row(cfg, ps, vs, nbs, bs)
                return r.coef[0], float(r.rhs[0]), float(r.h[0])
            est = NeighborEstimates.constant_velocity(
                nbs[0][None, :], nbs[1][None, :], [bs[0]], [bs[1]], [bs[2]]
            )
            return _half_plane(cfg, ps, vs, est, j)

        coef, rhs, h0 = row(0.0, np.zeros(3))
        d = p - nb[0]
        if j is None:
            normal, growth = q_weights(cfg.barrier) * d, cfg.barrier.bound_scale * b[1]
            normal /= math.sqrt(float(normal @ d))
        else:
            normal, growth = _escape_directions(16)[j], b[1]
        if not np.any(coef) or growth - float(normal @ (v - nb[1])) <= 0.0:
            continue  # an empty row, or opening (c ≤ 0: h cannot fall; held: the next test)
        # A command on the row's boundary (off its normal by a random step along it, which
        # may set the horizontal and vertical parts of n·(u − v) against each other), inside
        # the slowest lag's limit rows and the speed limits (A3's U(v)) and the rows that
        # keep those parts apart (`lag_part_rows`), outside the protection volume.
        u = v + (rhs - float(coef @ v)) / float(coef @ coef) * coef
        step = rng.normal(0.0, 2.0, 3)
        u = u + step - float(step @ coef) / float(coef @ coef) * coef
        parts = lag_part_rows(coef[None, :], np.array([rhs]), v, veh)
        if parts.n and np.any(parts.coef @ u < parts.rhs - 1e-9):
            continue
        if not (
            np.linalg.norm(u[:2] - v[:2]) <= veh.tau_slow_s * veh.accel_hor_max_mps2 * 0.9
            and abs(u[2] - v[2]) <= veh.tau_slow_s * veh.accel_vert_max_mps2 * 0.9
            and max(np.linalg.norm(u[:2]), np.linalg.norm(v[:2])) <= veh.speed_hor_max_mps * 0.9
            and max(abs(u[2]), abs(v[2])) <= veh.speed_vert_max_mps * 0.9
            and np.linalg.norm(p - nb[0]) > cfg.barrier.r_h_m
        ):
            continue
        for tau in lags_s:
            true = dataclasses.replace(veh, tau_s=tau, tau_min_s=None, tau_max_s=None)
            v_dot = velocity_rate(u, v, true)
            eps = 1e-5
            h_dot = (row(eps, v_dot)[2] - row(-eps, v_dot)[2]) / (2 * eps)
            worst = min(worst, h_dot + float(class_k(np.array(h0), cfg.barrier)))
        checked += 1
    return worst


@pytest.mark.parametrize("j", [None, 0, 5])
def test_the_row_holds_for_every_lag_in_the_configured_interval(j: int | None) -> None:
    """(A3) with the vehicle's true time constant anywhere in [tau_min_s, tau_max_s] (the
    flight configuration: 0.2-0.5 s about the 0.3 s its standoff plans with, the envelope
    campaign's range): a command on the row's boundary keeps ḣ ≥ −γ(h) whichever end the
    vehicle is, for the 3-D ball and a half-plane. The same rows for the 0.3 s lag alone
    promise too much to a vehicle at either end (the campaign's softened ticks: envelope
    encounter 510, a 0.41 s vehicle beside a slower intruder, had 93)."""
    lags = (ESCAPE.vehicle.tau_lo_s, ESCAPE.vehicle.tau_hi_s)
    assert lags == (0.2, 0.5)
    assert _worst_hdot_over_lags(ESCAPE, lags, np.random.default_rng(11), j) >= -1e-4
    assert _worst_hdot_over_lags(EXACT_LAG, lags, np.random.default_rng(11), j) < -0.1


def _held(cfg: FilterConfig, hold_s: float) -> FilterConfig:
    """`cfg` with its vehicle holding each command for `hold_s` (0: continuous time)."""
    return dataclasses.replace(cfg, vehicle=dataclasses.replace(cfg.vehicle, hold_s=hold_s))


def _lowest_h_over_the_hold(
    cfg: FilterConfig, p: Arr, v: Arr, u: Arr, est_at: Any, rows: int = 25
) -> float:
    """The lowest certificate h (`barrier_rows`, the largest candidate's) while command u is
    held for the flight configuration's tick from own state (p, v), flown by a vehicle whose
    true lag is either end of the interval (saturated, the configured limits), on `rows`
    substeps; `est_at(t)` the estimate t seconds into the hold."""
    hold, lowest = FLIGHT.vehicle.hold_s, math.inf
    for tau in (cfg.vehicle.tau_lo_s, cfg.vehicle.tau_hi_s):
        true = dataclasses.replace(
            cfg.vehicle, tau_s=tau, tau_min_s=None, tau_max_s=None, hold_s=0.0
        )
        car = PointMassVehicle(true, p, v)
        for i in range(1, rows + 1):
            car.step(u, hold / rows)
            h = barrier_rows(
                car.state.p_ned_m, car.state.v_ned_mps, est_at(i * hold / rows), cfg.barrier,
                cfg.vehicle,
            ).h[0]  # fmt: skip
            lowest = min(lowest, float(h))
    return lowest


def _lowest_h_over_held_ticks(
    cfg: FilterConfig, seed: int, cases: int, h0_m: float = 0.0
) -> tuple[float, float]:
    """The lowest certificate h (the largest candidate's, `barrier_rows`) over one command
    hold of the flight configuration's tick, from states placed so that the largest h is
    `h0_m`: the filter's command for a nominal into the neighbor, held by a vehicle whose
    true lag is either end of the interval (saturated, the configured limits), the estimate
    at constant velocity and the bound growing at ḃ, b̈ meanwhile. Returned apart for the
    states whose largest candidate at the tick is a half-plane (a fixed normal) and those
    where it is the 3-D ball or the horizontal candidate (a normal that turns)."""
    bar = cfg.barrier
    rng = np.random.default_rng(seed)
    filt = SafetyFilter(cfg)
    lowest = {True: math.inf, False: math.inf}
    flown = {True: 0, False: 0}
    for _ in range(100 * cases):
        if min(flown.values()) >= cases:
            break
        v = rng.normal(0.0, 4.0, 3) * np.array([1.0, 1.0, 0.3])
        v_hat = rng.normal(0.0, 4.0, 3) * np.array([1.0, 1.0, 0.3])
        b = (float(rng.uniform(0, 20)), float(rng.uniform(0, 3)), bar.neighbor_accel_max_mps2)
        ray = rng.normal(0.0, 1.0, 3) * np.array([1.0, 1.0, 0.3])
        ray /= np.linalg.norm(ray)

        def est(dist: float, t: float, ray: Arr = ray, v_hat: Arr = v_hat, b: Any = b) -> Any:
            return NeighborEstimates.constant_velocity(
                (dist * ray + t * v_hat)[None, :], v_hat[None, :],
                [b[0] + t * b[1] + 0.5 * t * t * b[2]], [b[1] + t * b[2]], [b[2]],
            )  # fmt: skip

        def rows(p: Arr, v: Arr, dist: float, t: float) -> BarrierRows:
            return barrier_rows(p, v, est(dist, t), bar, cfg.vehicle)

        def above(dist: float, v: Arr = v) -> float:
            return float(rows(np.zeros(3), v, dist, 0.0).h[0]) - h0_m

        lo, hi = bar.r_h_m, 400.0
        if not above(lo) < 0.0 < above(hi):
            continue
        for _ in range(60):  # the largest h is h0 at the neighbor's distance along the ray
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if above(mid) < 0.0 else (lo, mid)
        dist = hi
        res = filt.step(np.zeros(3), v, 8.0 * ray, est(dist, 0.0))
        coef = rows(np.zeros(3), v, dist, 0.0).coef[0]
        fixed = coef[2] == 0.0 and bool(
            np.any(np.all(np.isclose(_escape_directions(16), coef), axis=1))
        )
        if res.action is not Action.FILTER or flown[fixed] >= cases:
            continue
        low = _lowest_h_over_the_hold(
            cfg, np.zeros(3), v, res.u_ned_mps, functools.partial(est, dist)
        )
        lowest[fixed] = min(lowest[fixed], low)
        flown[fixed] += 1
    assert min(flown.values()) >= cases, flown
    return lowest[True], lowest[False]


@pytest.mark.slow
def test_a_command_held_until_the_next_tick_keeps_the_certificate() -> None:
    """Sampled data (docs/design.md §4.5): a command is held for a tick, and as v nears u the
    lag's acceleration decays, so a row met at the tick with the slowest lag's rate asks
    too little by its end. Rows for τ_hi·e^(T/τ_hi) (`VehicleConfig.tau_slow_s`, the flight
    configuration's 50 Hz) keep a half-plane's h ≥ 0 until the next tick from h = 0, at
    either end of the lag interval (the theorem); where the 3-D ball or the horizontal
    candidate is the row, its normal turns during the hold and that second-order part is
    not covered (measured here: 0.52 mm in the tightest geometry, ρ near r_h). The same
    rows for the instantaneous rate (T = 0) lost 4.8 mm (half-planes) and 2.95 cm (turning)
    on these states."""
    assert FLIGHT.vehicle.hold_s == pytest.approx(0.02)
    fixed, turning = _lowest_h_over_held_ticks(FLIGHT, 3, 25)
    assert fixed >= -1e-9
    assert turning >= -1e-3
    old_fixed, old_turning = _lowest_h_over_held_ticks(_held(FLIGHT, 0.0), 3, 25)
    assert old_fixed < -1e-3 and old_turning < -1e-2


@pytest.mark.slow
def test_a_held_command_keeps_the_certificate_from_above_zero_at_the_largest_alpha() -> None:
    """(A6): from h = h0 > 0 a row may lose up to κ h0 within the hold (its class-K term,
    αh, is met at the tick only), κ = `FilterConfig.hold_loss_share`. At the largest α the
    flight configuration's 50 Hz admits (κ = 0.95), a half-plane met at a tick from
    h0 = 0.5 m still keeps h ≥ 0 until the next."""
    bar = FLIGHT.barrier
    alpha = bar.alpha_per_s * 0.95 / FLIGHT.hold_loss_share
    cfg = dataclasses.replace(FLIGHT, barrier=dataclasses.replace(bar, alpha_per_s=alpha))
    assert cfg.hold_loss_share == pytest.approx(0.95)
    fixed, _ = _lowest_h_over_held_ticks(cfg, 5, 15, h0_m=0.5)
    assert fixed >= -1e-9


def test_a_class_k_slope_too_steep_for_the_tick_is_refused() -> None:
    """(A6) refused where κ > 1, naming the keys (α = 50 per s at 50 Hz: κ = 1.2)."""
    assert FLIGHT.hold_loss_share == pytest.approx(0.0716, abs=1e-3)
    with pytest.raises(ConfigError) as err:
        dataclasses.replace(FLIGHT, barrier=dataclasses.replace(FLIGHT.barrier, alpha_per_s=50.0))
    assert "barrier.alpha_per_s" in str(err.value) and "daemon.tick_hz" in str(err.value)


def _lowest_h_after_an_opening_row(cfg: FilterConfig) -> float:
    """A still neighbor 15 m ahead of a vehicle at rest, its bound 5 m (h = 0 and c = 0 for
    the 3-D ball, the horizontal candidate and the half-plane towards it: empty rows in
    continuous time) and the nominal at 8 m/s into it: the lowest h over the flight
    configuration's hold of the filter's command, at either end of the lag interval."""
    bar, a = cfg.barrier, cfg.barrier.neighbor_accel_max_mps2
    p, v = np.array([0.0, 0.0, -30.0]), np.zeros(3)

    def est(t: float) -> NeighborEstimates:
        return NeighborEstimates.constant_velocity(
            [[bar.r_h_m + 5.0, 0.0, -30.0]], [[0.0, 0.0, 0.0]], [5.0 + 0.5 * a * t * t],
            [a * t], [a],
        )  # fmt: skip

    res = SafetyFilter(cfg).step(p, v, np.array([8.0, 0.0, 0.0]), est(0.0))
    assert float(res.h[0]) == pytest.approx(0.0, abs=1e-12)
    return _lowest_h_over_the_hold(cfg, p, v, res.u_ned_mps, est)


def test_a_held_command_cannot_start_closing_unseen() -> None:
    """Sampled data: at c ≤ 0 a row is empty in continuous time (h cannot fall), but a
    command held for a tick can start us closing on the neighbor, and h then falls until
    the next tick (4 cm in one 20 ms hold at the flight configuration from h = 0, c = 0,
    the nominal into the neighbor). Under a held command such rows keep c ≤ 0 where h is
    near 0 (`barrier._opening_rows`): h ≥ 0 until the next tick."""
    assert _lowest_h_after_an_opening_row(FLIGHT) >= -1e-9
    assert _lowest_h_after_an_opening_row(_held(FLIGHT, 0.0)) < -0.01


def test_a_tick_longer_than_the_fastest_lag_is_refused() -> None:
    """The sampled-data certificate needs the hold no longer than the fastest lag (its rate
    at the hold's end is least for the slowest lag only then): refused, naming the keys."""
    with pytest.raises(ConfigError) as err:
        dataclasses.replace(FLIGHT.vehicle, hold_s=0.25)
    assert "daemon.tick_hz" in str(err.value) and "vehicle.tau_min_s" in str(err.value)


@pytest.mark.parametrize("alpha", [1.0, 3.0])
def test_a_neighbor_faster_than_us_from_behind_is_escaped_sideways(alpha: float) -> None:
    """Issue 36, finding 3: overtaken on our own line at 14 m/s (our speed limit is 12), the
    line of sight offers no escape (A4 fails) and braking alone lost separation (9.92 m,
    119 ticks, measured); a half-plane to the side certifies, and ground truth stays
    ≥ r_min. At α = 3 the row binds later, when the line of sight still had the largest h
    and was chosen: the vehicle sped up ahead of the neighbor to its speed limit and lost
    separation (8.48 m, 180 ticks, measured) until a candidate it cannot open along (the
    neighbor closes faster than we can fly) was no longer chosen while one that can has
    h ≥ 0."""
    behind = [{
        "id": "B", "icao": 0xABC321,
        "motion": {"kind": "straight", "p0_ned_m": [-60, 0, -50], "v_ned_mps": [14, 0, 0]},
    }]  # fmt: skip
    base = dataclasses.replace(
        FLIGHT, barrier=dataclasses.replace(FLIGHT.barrier, alpha_per_s=alpha)
    )
    old = run_closed_loop(_scenario("behind", behind), _escape(base, 0)).summary()  # type: ignore[arg-type]
    assert old["violations"] > 0
    s = run_closed_loop(_scenario("behind", behind), _escape(base, 16)).summary()  # type: ignore[arg-type]
    assert s["violations"] == 0 and s["min_true_separation_m"] >= ESCAPE.barrier.r_h_m
    assert s["reached_goal"]


@pytest.mark.parametrize("offset_m", [20.0, 30.0])
def test_traffic_that_passes_clear_to_the_side_is_left_alone(offset_m: float) -> None:
    """Issue 36, finding 1: a head-on at 16 m/s closing that would pass 2-3 r_min to the
    side (the neighbor's state known, its acceleration ≤ a_max): braking along the line of
    sight deviated up to 10 m/s (measured); with sideways escape no tick deviates by
    0.5 m/s or more, and ground truth keeps the offset."""
    head_on = [{
        "id": "X", "icao": 0xABC123,
        "motion": {"kind": "head_on", "speed_mps": 8.0, "meet_time_s": 20.0,
                   "own_speed_mps": 8.0, "lateral_offset_m": offset_m},
    }]  # fmt: skip

    def deviation(cfg: FilterConfig) -> tuple[int, float]:
        r = run_closed_loop(_scenario("clear", head_on), cfg)  # type: ignore[arg-type]
        dev = np.linalg.norm(r.u_cmd_ned_mps - r.u_nom_ned_mps, axis=1)
        return int(np.count_nonzero(dev >= 0.5)), r.min_true_separation_m

    # the old code: the line of sight only, braking planned at 1.5 m/s² (as then shipped)
    old_ticks, _ = deviation(_escape(BUNDLED["crowded"], 0))
    assert old_ticks > 100
    ticks, sep = deviation(ESCAPE)
    assert ticks == 0
    assert sep >= offset_m - 0.5


@pytest.mark.parametrize(
    "case",
    [
        # envelope 835: born 62 m west, no velocity yet (b = 65 m growing at 40 m/s); we are
        # at rest. The largest was a half-plane beyond the neighbor: flown towards it, 5.6 m.
        dict(p=[-2.7, -62.0], v=[0.0, 0.0], v_hat=[1.3, 4.8], b=65.0, b_dot=40.0, ball=False),
        # envelope 232: born 11 m away (b = 30 m, ḃ = 5 m/s), a slow neighbor we fly towards.
        # The largest was a half-plane nearly across our path: passed at 9.8 m.
        dict(p=[-9.8, -5.7], v=[-2.9, -4.3], v_hat=[-0.7, -1.1], b=29.8, b_dot=4.9, ball=True),
    ],
)
def test_outside_every_candidate_the_row_leads_away_from_the_neighbor(
    case: dict[str, Any],
) -> None:
    """A track born with every h < 0 (no certificate, only a violation to shrink): the row
    never comes from a half-plane through or beyond the neighbor, and it is the largest
    ball's (the line of sight, away) wherever the vehicle can open the distance along it
    faster than the neighbor closes plus its bound grows. Both losses were measured."""
    p = np.array([0.0, 0.0, -50.0])
    est = NeighborEstimates(
        p + np.array([*case["p"], 0.0])[None], np.array([[*case["v_hat"], 0.0]]),
        np.array([case["b"]]), np.array([case["b_dot"]]), np.array([0.3]), np.zeros((1, 3)),
    )  # fmt: skip
    v = np.array([*case["v"], 0.0])
    away = -np.array(case["p"]) / np.linalg.norm(case["p"])
    for u_ref in (None, v + np.array([-1.0, -1.0, 0.0])):
        rows = barrier_rows(p, v, est, ESCAPE.barrier, ESCAPE.vehicle, u_ref)
        assert rows.h[0] < 0.0  # the largest candidate's h: no certificate here
        normal = rows.coef[0, :2] / np.linalg.norm(rows.coef[0, :2])
        assert float(normal @ away) > (0.95 if case["ball"] else 0.0), normal


@pytest.mark.slow
def test_a_head_on_at_16_mps_closing_is_first_deviated_at_most_6_s_before_it(
    tmp_path: Path,
) -> None:
    """Issue 36, finding 1 (acts early): `configs/scenarios/head_on.toml` with the intruder
    at 8 m/s (16 m/s closing, 3 m offset), full MAVLink path in lockstep. Braking planned
    at 1.5 m/s² for every row (shipped until the crowd rule) first deviated ≥ 0.5 m/s
    9.4 s before the unmitigated closest approach (measured); the flight configuration
    (3.0 for a neighbor alone) at most 6 s before it, the truth ≥ r_min."""
    data = tomllib.loads((CONFIGS / "scenarios" / "head_on.toml").read_text())
    data["intruder"][0]["motion"]["speed_mps"] = 8.0
    data["duration_s"] = 30.0
    sc = parse_scenario(data)
    cfg = load_config(CONFIGS / "companion.toml")
    run_lockstep(sc, dataclasses.replace(cfg, traffic=cfg.traffic.deaf()), tmp_path / "deaf")
    with (tmp_path / "deaf" / "truth.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    own = {r["t_s"]: r for r in rows if r["id"] == "own"}
    keys = ("north_m", "east_m", "down_m")
    sep = [
        (math.dist([float(own[r["t_s"]][k]) for k in keys], [float(r[k]) for k in keys]),
         float(r["t_s"]))
        for r in rows if r["id"] != "own" and r["t_s"] in own
    ]  # fmt: skip
    d_cpa, t_cpa = min(sep)
    assert d_cpa < cfg.barrier.r_h_m  # a conflict unmitigated
    s = run_lockstep(sc, cfg, tmp_path / "ours")
    assert s["violations"] == 0 and s["min_true_separation_m"] >= cfg.barrier.r_h_m
    first = next(
        rec["t_s"]
        for topic, rec in iter_log(tmp_path / "ours" / "companion.mcap", [])
        if topic == "/companion/tick"
        and rec["u_cmd_ned_mps"] is not None
        and math.dist(rec["u_cmd_ned_mps"], rec["u_nom_ned_mps"]) >= 0.5
    )
    assert 0.0 < t_cpa - first <= 6.0
