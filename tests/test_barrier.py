"""Barrier rows against finite differences of h along the modelled (worst-case) motion."""

import dataclasses

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.config import BarrierConfig, VehicleConfig
from companion.core.barrier import (
    BarrierRows,
    NeighborEstimates,
    barrier_rows,
    class_k,
    q_distance,
)
from companion.errors import ConfigError

VEH = VehicleConfig(tau_s=0.3, accel_hor_max_mps2=5.0)


Arr = NDArray[np.float64]


def _h_along(
    s: float,
    own: tuple[Arr, Arr, Arr],
    nb: tuple[Arr, Arr, Arr],
    bound: tuple[float, float, float],
    cfg: BarrierConfig,
) -> float:
    """h after s seconds: own (p, v, v̇) at constant v̇; the estimate (p̂, v̂, â) at constant
    â; the bound b(s) = b + ḃ s + ½ b̈ s² (the worst-case neighbor sits on its surface)."""
    p, v, v_dot = own
    p_hat, v_hat, a_hat = nb
    b, b_dot, b_ddot = bound
    est = NeighborEstimates(
        (p_hat + s * v_hat + 0.5 * s * s * a_hat)[None, :],
        (v_hat + s * a_hat)[None, :],
        np.array([b + s * b_dot + 0.5 * b_ddot * s * s]),
        np.array([b_dot + s * b_ddot]),
        np.array([b_ddot]),
        a_hat[None, :],
    )
    p_s = p + s * v + 0.5 * s * s * v_dot
    return float(barrier_rows(p_s, v + s * v_dot, est, cfg, VEH).h[0])


def _ratio(
    rows: BarrierRows,
    u: Arr,
    own: tuple[Arr, Arr],
    nb: tuple[Arr, Arr, Arr],
    bound: tuple[float, float, float],
    cfg: BarrierConfig,
) -> tuple[float, float]:
    """(coef·u − rhs) / (ḣ + α h) of the first row for command u, with ḣ the central
    difference of h along the motion that u starts (lagged or kinematic as `cfg`), and h."""
    p, v = own
    motion = (p, v, (u - v) / VEH.tau_s) if cfg.lag_model else (p, u, np.zeros(3))
    eps = 1e-5
    h0 = _h_along(0.0, motion, nb, bound, cfg)
    h_dot = (_h_along(eps, motion, nb, bound, cfg) - _h_along(-eps, motion, nb, bound, cfg)) / (
        2 * eps
    )
    return float(rows.coef[0] @ u - rows.rhs[0]) / (h_dot + float(class_k(np.array(h0), cfg))), h0


@pytest.mark.parametrize("r_v", [5.0, 2.5, 12.0])
@pytest.mark.parametrize("lag", [False, True])
def test_row_is_exact_hdot_along_worst_case_motion(lag: bool, r_v: float) -> None:
    """coef·u − rhs = λ (ḣ + α h) with one λ > 0 for every u, where ḣ is the finite
    difference along the estimate's motion with the bound growing at ḃ, b̈ (a neighbor on
    the surface, accelerating towards us). ε_v and a_max in the configuration must change
    nothing: they are counted in b once. Q ≠ I (r_v ≠ r_h) included."""
    cfg = BarrierConfig(
        lag_model=lag,
        r_h_m=5.0,
        r_v_m=r_v,
        alpha_per_s=0.7,
        velocity_error_mps=1.0,
        neighbor_accel_max_mps2=3.0,
    )
    rng = np.random.default_rng(3)
    checked = 0
    while checked < 40:
        p = rng.normal(0, 20, 3)
        v = rng.normal(0, 4, 3)
        p_hat = p + rng.normal(0, 30, 3)
        v_hat = rng.normal(0, 4, 3)
        a_hat = rng.normal(0, 1, 3)
        bound = (1.5, float(rng.uniform(0, 2)), float(rng.uniform(0, 3)))
        est = NeighborEstimates(
            p_hat[None, :],
            v_hat[None, :],
            np.array([bound[0]]),
            np.array([bound[1]]),
            np.array([bound[2]]),
            a_hat[None, :],
        )
        rows = barrier_rows(p, v, est, cfg, VEH)
        if q_distance(p - p_hat, cfg) < cfg.r_h_m or not np.any(rows.coef[0]):
            continue  # inside the volume the turn term is bounded; opening rows are empty
        ratios: list[float] = []
        for _ in range(4):
            ratio, h0 = _ratio(rows, rng.normal(0, 5, 3), (p, v), (p_hat, v_hat, a_hat), bound, cfg)
            assert rows.h[0] == pytest.approx(h0)
            ratios.append(ratio)
        assert min(ratios) > 0
        assert float(np.ptp(ratios)) < 1e-4 * max(1.0, abs(float(np.mean(ratios))))
        if not lag:
            assert ratios[0] == pytest.approx(1.0, rel=1e-4)
        checked += 1


def test_opening_rows_are_empty_and_h_cannot_fall() -> None:
    """c ≤ 0: h does not depend on u to first order and ḣ = −c ≥ 0, so the row is 0 ≥ 0."""
    cfg = BarrierConfig(r_h_m=10.0)
    p, v = np.zeros(3), np.array([-5.0, 0.0, 0.0])
    est = NeighborEstimates.exact(np.array([[40.0, 0.0, 0.0]]), np.array([[3.0, 0.0, 0.0]]))
    rows = barrier_rows(p, v, est, cfg, VEH)
    assert np.all(rows.coef == 0.0) and rows.rhs[0] == 0.0
    assert rows.h[0] == pytest.approx(30.0)  # no credit for opening: β(c ≤ 0) = 0


def test_distance_form_values_and_ellipsoid() -> None:
    cfg = BarrierConfig(r_h_m=10.0, r_v_m=5.0, lag_model=False)
    d = np.array([[6.0, 8.0, 0.0], [0.0, 0.0, 5.0]])
    assert q_distance(d, cfg) == pytest.approx([10.0, 10.0])  # both on the ellipsoid surface
    est = NeighborEstimates.constant_velocity(
        -d, np.zeros((2, 3)), np.array([1.0, 0.0]), np.zeros(2), np.zeros(2)
    )
    rows = barrier_rows(np.zeros(3), np.zeros(3), est, cfg, VEH)
    # A Euclidean bound of 1 m is up to 2 m in Q-distance when r_h/r_v = 2: the 3-D ball's
    # h is −2 for the first; its horizontal-separation candidate (s = 1) gives −1, the row's.
    assert rows.h == pytest.approx([-1.0, 0.0])
    paper = dataclasses.replace(cfg, form="paper")
    only_3d = barrier_rows(np.zeros(3), np.zeros(3), est, paper, VEH)
    assert only_3d.h[0] == pytest.approx(10.0**2 - 2.0 - 10.0)  # paper form: no candidate


def test_lag_form_is_more_conservative_when_closing() -> None:
    p, v = np.zeros(3), np.array([10.0, 0.0, 0.0])
    est = NeighborEstimates.constant_velocity(
        np.array([[60.0, 0.0, 0.0]]), np.array([[-10.0, 0.0, 0.0]]), [0.0], [0.5], [0.0]
    )
    kin = barrier_rows(p, v, est, BarrierConfig(lag_model=False), VEH)
    lag = barrier_rows(p, v, est, BarrierConfig(lag_model=True, brake_accel_mps2=2.0), VEH)
    # closing 20 m/s on the estimate + ḃ 0.5 on its surface: τ c + c²/(2 a) at c = 20.5
    assert kin.h[0] - lag.h[0] == pytest.approx(0.3 * 20.5 + 20.5**2 / 4.0)


def test_coincidence_with_lateral_velocity_keeps_the_row_meaningful() -> None:
    """ρ = 1e-4 m with 5 m/s lateral relative velocity: the turn term ∝ 1/ρ made the rhs
    −7.5e4 (any command passed at h = −25); bounded by 1/r_h it asks for an escape."""
    cfg = BarrierConfig(r_h_m=10.0, brake_accel_mps2=2.0)
    est = NeighborEstimates.exact(np.array([[-1e-4, 0.0, 0.0]]), np.array([[3.0, -5.0, 0.0]]))
    rows = barrier_rows(np.zeros(3), np.zeros(3), est, cfg, VEH)
    assert rows.h[0] < -9.0
    assert rows.rhs[0] > 0.0  # the row needs a positive escape speed along n


def test_invalid_and_coincident_inputs_stay_finite() -> None:
    p_hat = np.array([[np.nan, 0, 0], [0.0, 0.0, 0.0], [1e308, 1e308, 0.0]])
    est = NeighborEstimates.constant_velocity(
        p_hat, np.zeros((3, 3)), np.array([0.0, 0.0, np.inf]), np.zeros(3), np.zeros(3)
    )
    rows = barrier_rows(np.zeros(3), np.zeros(3), est, BarrierConfig(lag_model=False), VEH)
    assert rows.valid.tolist() == [False, True, False]
    assert np.all(np.isfinite(rows.coef)) and np.all(np.isfinite(rows.rhs))
    assert np.isfinite(rows.h[1]) and rows.h[1] < 0
    assert np.linalg.norm(rows.coef[1]) == pytest.approx(1.0)


@pytest.mark.parametrize("lag", [False, True])
def test_horizontal_candidate_is_exact_and_taken_only_when_larger(lag: bool) -> None:
    """Beside the 3-D ball of radius b (Q-radius s·b) the row may certify by horizontal
    separation (Q = diag(1, 1, 0), s = 1, its own deceleration) against b − b_v, where b_v
    is the bound's vertical-only part (pressure altitude). Where that h is the larger it is
    the row, and it is exact ḣ + α h along the worst-case motion of the horizontal barrier
    (the neighbor on the cylinder's side, the bound growing at ḃ, b̈); elsewhere the row is
    what it would be without b_v."""
    cfg = BarrierConfig(
        lag_model=lag, r_h_m=5.0, r_v_m=2.5, alpha_per_s=0.7, brake_accel_hor_mps2=3.0
    )
    # Q = diag(1, 1, ~0), its own deceleration: the candidate alone
    hor = dataclasses.replace(cfg, r_v_m=1e9, brake_accel_mps2=3.0)
    rng = np.random.default_rng(11)
    taken = kept = 0
    while taken < 30 or kept < 10:
        p, v = rng.normal(0, 20, 3), rng.normal(0, 4, 3)
        p_hat = p + rng.normal(0, 40, 3)
        v_hat, a_hat = rng.normal(0, 4, 3), np.zeros(3)
        vert = float(rng.uniform(0.0, 40.0))
        b = (vert + 1.5, float(rng.uniform(0, 2)), float(rng.uniform(0, 3)))
        est = NeighborEstimates(
            p_hat[None, :], v_hat[None, :], np.array([b[0]]), np.array([b[1]]),
            np.array([b[2]]), a_hat[None, :], np.array([vert]),
        )  # fmt: skip
        plain = barrier_rows(p, v, dataclasses.replace(est, vertical_m=None), cfg, VEH)
        rows = barrier_rows(p, v, est, cfg, VEH)
        wide = (b[0] - vert, b[1], b[2])
        h_hor = _h_along(0.0, (p, v, np.zeros(3)), (p_hat, v_hat, a_hat), wide, hor)
        assert rows.h[0] == pytest.approx(max(plain.h[0], h_hor), abs=1e-6)
        if h_hor <= plain.h[0]:
            assert rows.coef[0] == pytest.approx(plain.coef[0]) and rows.rhs[0] == pytest.approx(
                plain.rhs[0]
            )
            kept += 1
            continue
        if np.hypot(*(p - p_hat)[:2]) < cfg.r_h_m or not np.any(rows.coef[0]):
            continue
        nb = (p_hat, v_hat, a_hat)
        r1, r2 = (_ratio(rows, rng.normal(0, 5, 3), (p, v), nb, wide, hor)[0] for _ in range(2))
        assert r1 > 0 and r1 == pytest.approx(r2, rel=1e-4)
        assert rows.coef[0][2] == 0.0  # horizontal: the vertical command is free
        taken += 1


def _crowd_cfgs() -> tuple[BarrierConfig, BarrierConfig, BarrierConfig]:
    """(with the crowd rule, the same alone at 3.0, the same at the crowded 1.5)."""
    base = BarrierConfig(
        alpha_per_s=3.0, brake_accel_mps2=1.5, brake_accel_hor_mps2=3.0,
        neighbor_accel_max_mps2=1.5, escape_directions=16,
    )  # fmt: skip
    rule = dataclasses.replace(base, brake_accel_hor_crowded_mps2=1.5, crowded_h_m=100.0)
    return rule, base, dataclasses.replace(base, brake_accel_hor_mps2=1.5)


def _head_on(ahead_m: Arr) -> NeighborEstimates:
    """Neighbors at `ahead_m` metres north of us (one each), flying south at 10 m/s."""
    n = ahead_m.size
    p = np.stack([ahead_m, np.linspace(0.0, 3.0, n), np.zeros(n)], axis=1)
    v = np.tile([-10.0, 0.0, 0.0], (n, 1))
    return NeighborEstimates.constant_velocity(
        p, v, np.full(n, 5.0), np.full(n, 1.0), np.full(n, 1.5)
    )


def test_one_neighbor_alone_takes_the_whole_planned_deceleration() -> None:
    rule, alone, _ = _crowd_cfgs()
    p, v = np.zeros(3), np.array([8.0, 0.0, 0.0])
    for ahead in (60.0, 120.0, 250.0):
        est = _head_on(np.array([ahead]))
        got, want = barrier_rows(p, v, est, rule, VEH), barrier_rows(p, v, est, alone, VEH)
        assert np.array_equal(got.coef, want.coef) and np.array_equal(got.rhs, want.rhs)
        assert np.array_equal(got.h, want.h)


def test_in_a_crowd_rows_plan_the_smaller_deceleration_where_it_still_certifies() -> None:
    """Two neighbors ahead, both with h < crowded_h_m: the farther has h ≥ 0 at 1.5, so its
    row is the 1.5 one (it acts earlier); the nearer is at h < 0 at 1.5 but ≥ 0 at 3.0, so
    it keeps the 3.0 certificate. h is the 3.0 h (the larger), and a lone third far away
    does not make a crowd."""
    rule, alone, tight = _crowd_cfgs()
    p, v = np.zeros(3), np.array([8.0, 0.0, 0.0])
    est = _head_on(np.array([75.0, 160.0]))
    got = barrier_rows(p, v, est, rule, VEH)
    hi, lo = barrier_rows(p, v, est, alone, VEH), barrier_rows(p, v, est, tight, VEH)
    assert (hi.h < rule.crowded_h_m).all()
    assert lo.h[0] < 0.0 <= hi.h[0] and lo.h[1] >= 0.0  # the case this test is about
    assert np.array_equal(got.h, hi.h)
    assert np.array_equal(got.coef[0], hi.coef[0]) and got.rhs[0] == hi.rhs[0]
    assert np.array_equal(got.coef[1], lo.coef[1]) and got.rhs[1] == lo.rhs[1]
    assert lo.rhs[1] > hi.rhs[1]  # the 1.5 row asks more of the command: it acts earlier
    lone = _head_on(np.array([75.0, 900.0]))
    got_lone = barrier_rows(p, v, lone, rule, VEH)
    assert np.array_equal(got_lone.rhs, barrier_rows(p, v, lone, alone, VEH).rhs)


def test_crowded_braking_above_the_planned_braking_is_refused() -> None:
    with pytest.raises(ConfigError, match="brake_accel_hor_crowded_mps2"):
        BarrierConfig(brake_accel_hor_mps2=1.5, brake_accel_hor_crowded_mps2=3.0)
