"""Safety-filter QP: pass-through, agreement with an independent solver, fallbacks."""

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import Bounds, LinearConstraint, minimize

from companion.config import BarrierConfig, FilterConfig, QpConfig
from companion.core.barrier import NeighborEstimates, barrier_rows
from companion.core.cpa import closest_approach, closest_approach_floats
from companion.core.filter import Action, SafetyFilter, on_our_path, on_our_path_floats
from companion.core.qp import DaqpBackend, PiqpBackend, QpProblem, QpStatus
from companion.errors import SolverError

P0 = np.zeros(3)
V0 = np.array([8.0, 0.0, 0.0])
U_NOM = np.array([10.0, 0.0, 0.0])


def _scipy_solve(qp: QpProblem) -> np.ndarray:
    """Independent solve with scipy's trust-constr (interior point on the same QP)."""
    res = minimize(
        lambda x: 0.5 * x @ qp.P @ x + qp.c @ x,
        np.zeros_like(qp.c),
        jac=lambda x: qp.P @ x + qp.c,
        hess=lambda x: qp.P,
        method="trust-constr",
        constraints=[LinearConstraint(qp.G, qp.h_l, qp.h_u)],
        bounds=Bounds(qp.x_l, qp.x_u),
        options={"gtol": 1e-10, "xtol": 1e-12, "maxiter": 5000},
    )
    assert res.status in (1, 2), res.message
    return np.asarray(res.x)


def _random_neighbors(rng: np.random.Generator, n: int) -> NeighborEstimates:
    r = rng.uniform(40.0, 140.0, n)
    th = rng.uniform(-0.6, 0.6, n)
    p = np.stack([r * np.cos(th), r * np.sin(th), rng.uniform(-3, 3, n)], axis=1)
    v = np.concatenate(
        [rng.uniform(-10, 2, (n, 1)), rng.uniform(-3, 3, (n, 1)), np.zeros((n, 1))], 1
    )
    return NeighborEstimates.constant_velocity(
        p, v, rng.uniform(0, 3, n), rng.uniform(0, 0.5, n), np.full(n, 0.5)
    )


@pytest.mark.parametrize("backend", ["piqp", "daqp"])
def test_qp_matches_independent_solver(backend: str) -> None:
    cfg = FilterConfig(qp=QpConfig(backend=backend))  # type: ignore[arg-type]
    filt = SafetyFilter(cfg)
    rng = np.random.default_rng(11)
    checked = 0
    goal = np.array([500.0, 20.0, 0.0])
    for _ in range(40):
        est = _random_neighbors(rng, int(rng.integers(1, 6)))
        res = filt.step(P0, V0, U_NOM, est, goal)
        if res.action is not Action.FILTER:
            continue
        rows = barrier_rows(P0, V0, est, cfg.barrier, cfg.vehicle)
        assert res.u_target_ned_mps is not None
        qp = filt.main_problem(P0, V0, res.u_target_ned_mps, rows.coef, rows.rhs, goal)
        x_ref = _scipy_solve(qp)
        assert res.u_ned_mps == pytest.approx(x_ref[:3], abs=2e-3)
        assert res.delta == pytest.approx(x_ref[3], abs=2e-3)
        assert np.all(rows.coef @ res.u_ned_mps >= rows.rhs - 1e-5 * (1 + np.abs(rows.rhs)))
        checked += 1
    assert checked >= 10


def test_returns_nominal_exactly_when_safe() -> None:
    filt = SafetyFilter(FilterConfig())
    far = NeighborEstimates.exact(np.array([[0.0, 3000.0, 0.0]]), np.zeros((1, 3)))
    for est in (NeighborEstimates.empty(), far):
        res = filt.step(P0, V0, U_NOM, est)
        assert res.action is Action.PASS
        assert np.array_equal(res.u_ned_mps, U_NOM)
        assert not res.intervened


def test_unsafe_nominal_is_changed_minimally_and_safely() -> None:
    cfg = FilterConfig()
    filt = SafetyFilter(cfg)
    est = NeighborEstimates.exact(np.array([[110.0, 2.0, 0.0]]), np.array([[-10.0, 0.0, 0.0]]))
    res = filt.step(P0, V0, U_NOM, est)
    assert res.action is Action.FILTER
    assert res.active.tolist() == [True]
    assert res.u_ned_mps[0] < U_NOM[0]


def test_piqp_and_daqp_agree() -> None:
    rng = np.random.default_rng(5)
    a = SafetyFilter(FilterConfig(qp=QpConfig(backend="piqp")))
    b = SafetyFilter(FilterConfig(qp=QpConfig(backend="daqp")))
    for _ in range(30):
        est = _random_neighbors(rng, 4)
        ra, rb = a.step(P0, V0, U_NOM, est), b.step(P0, V0, U_NOM, est)
        assert ra.action == rb.action
        if ra.action is Action.FILTER:
            assert ra.u_ned_mps == pytest.approx(rb.u_ned_mps, abs=1e-3)


@pytest.mark.parametrize("backend", ["piqp", "daqp"])
def test_bad_inputs_give_finite_typed_results(
    backend: str, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = FilterConfig(qp=QpConfig(backend=backend), barrier=BarrierConfig(max_neighbors=200))  # type: ignore[arg-type]
    filt = SafetyFilter(cfg)
    nan_nb = NeighborEstimates.exact(
        np.array([[np.nan, 0.0, 0.0], [100.0, 0.0, 0.0]]),
        np.array([[0.0, 0.0, 0.0], [-10.0, 0.0, 0.0]]),
    )
    res = filt.step(P0, V0, U_NOM, nan_nb)
    assert res.valid.tolist() == [False, True] and "non-finite" in res.reason
    assert np.all(np.isfinite(res.u_ned_mps))

    with caplog.at_level(logging.WARNING):
        res = filt.step(np.array([np.nan, 0, 0]), V0, U_NOM, nan_nb)
    assert res.action is Action.BRAKE and np.array_equal(res.u_ned_mps, np.zeros(3))
    assert "non-finite own state" in res.reason
    res = filt.step(P0, V0, np.array([np.inf, 0, 0]), nan_nb)
    assert res.action is Action.BRAKE

    coincident = NeighborEstimates.exact(np.zeros((1, 3)), np.zeros((1, 3)))
    res = filt.step(P0, V0, U_NOM, coincident)
    assert res.action is not Action.BRAKE and res.h[0] < 0
    assert np.all(np.isfinite(res.u_ned_mps))

    # Boxed in: neighbors on every side, closing fast → no safe command exists.
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.stack([12 * np.cos(ang), 12 * np.sin(ang), np.zeros(12)], axis=1)
    est = NeighborEstimates.exact(ring, -ring / 12 * 6.0)
    res = filt.step(P0, V0, U_NOM, est)
    assert res.action is Action.SOFTENED
    assert res.qp_status in (QpStatus.PRIMAL_INFEASIBLE, QpStatus.MAX_ITER, QpStatus.NUMERICS)
    assert np.all(np.isfinite(res.u_ned_mps)) and np.linalg.norm(res.u_ned_mps[:2]) <= 12.0

    # More neighbors than the limit: the most urgent 200 are used.
    many = _random_neighbors(np.random.default_rng(1), 500)
    res = filt.step(P0, V0, U_NOM, many)
    assert int(res.considered.sum()) == 200
    worst_out = np.max(res.h[res.considered])
    assert np.all(res.h[~res.considered] >= worst_out)
    assert np.all(np.isfinite(res.u_ned_mps))


def test_output_within_speed_limits() -> None:
    filt = SafetyFilter(FilterConfig())
    res = filt.step(P0, V0, np.array([100.0, 100.0, 50.0]), NeighborEstimates.empty())
    assert np.hypot(*res.u_ned_mps[:2]) == pytest.approx(12.0)
    assert res.u_ned_mps[2] == pytest.approx(3.0)


@pytest.mark.parametrize("backend_cls", [PiqpBackend, DaqpBackend])
def test_backend_rejects_wrong_shapes(backend_cls: type) -> None:
    qp = QpProblem(
        np.eye(2), np.zeros(2), np.ones((1, 3)), np.zeros(1), np.ones(1), -np.ones(2), np.ones(2)
    )
    with pytest.raises(SolverError, match="G has shape"):
        backend_cls().solve(qp)


_COORD = st.floats(-300.0, 300.0, allow_nan=False) | st.sampled_from([0.0, 10.0, -10.0])


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(_COORD, _COORD, _COORD),
    st.lists(st.tuples(*[_COORD] * 6), min_size=0, max_size=4),
    st.sets(st.integers(0, 3), max_size=2),
)
def test_the_float_path_check_is_the_numpy_one(
    u: tuple[float, ...], rows: list[tuple[float, ...]], nan_rows: set[int]
) -> None:
    """`on_our_path_floats` (a few neighbors) says what `on_our_path` (numpy) says, on
    random states, a neighbor moving with us (w = 0) and non-finite estimates."""
    arr = np.array(rows, dtype=float).reshape(-1, 6)
    arr[[i for i in nan_rows if i < len(arr)]] = np.nan
    arr = np.vstack([arr, np.concatenate([u, np.zeros(3)])[None]])  # our own velocity
    v_hat, toward = arr[:, :3], arr[:, 3:]
    un = np.array(u)
    floats = on_our_path_floats(un, v_hat, toward, 10.0, 10.0)
    assert (
        floats.dtype == bool
        and floats.tolist() == on_our_path(un, v_hat, toward, 10.0, 10.0).tolist()
    )


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(*[_COORD] * 6), min_size=1, max_size=4))
def test_the_float_path_closest_approach_is_the_numpy_one(rows: list[tuple[float, ...]]) -> None:
    """`closest_approach_floats` gives `closest_approach`'s time and separations to
    rounding, receding and relatively still neighbors included."""
    arr = np.array([*rows, (5.0, 0.0, 0.0, 0.0, 0.0, 0.0)], dtype=float)  # still: t = 0
    d, w = arr[:, :3], arr[:, 3:]
    ref = closest_approach(d, w)
    got = np.array(closest_approach_floats(d, w))
    want = np.stack([ref.t_cpa_s, ref.d_hor_m, ref.d_alt_m], axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
