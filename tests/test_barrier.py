"""Barrier rows against finite differences of h along the modelled dynamics."""

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.config import BarrierConfig, VehicleConfig
from companion.core.barrier import NeighborEstimates, barrier_rows, q_distance

VEH = VehicleConfig(tau_s=0.3, accel_hor_max_mps2=5.0)


Arr = NDArray[np.float64]


def _h_along(
    s: float,
    x: tuple[Arr, Arr, Arr, Arr, float],
    x_dot: tuple[Arr, Arr, Arr, float],
    cfg: BarrierConfig,
) -> float:
    """h at state x + s·ẋ; x = (p, v, p̂, v̂, b), ẋ = (ṗ, v̇, v̂, ḃ) (neighbor at constant v̂)."""
    p, v, p_hat, v_hat, b = x
    p_dot, v_dot, p_hat_dot, b_dot = x_dot
    est = NeighborEstimates(
        (p_hat + s * p_hat_dot)[None, :], v_hat[None, :], np.array([b + s * b_dot]), np.array([0.0])
    )
    return float(barrier_rows(p + s * p_dot, v + s * v_dot, est, cfg, VEH).h[0])


@pytest.mark.parametrize("form,lag", [("distance", False), ("distance", True), ("paper", False)])
def test_row_is_hdot_plus_alpha_h(form: str, lag: bool) -> None:
    """coef·u − rhs = λ (ḣ + α h) with one λ > 0 for every u (ε_v = a_nb = 0, ḃ given)."""
    cfg = BarrierConfig(
        form=form,  # type: ignore[arg-type]
        lag_model=lag,
        r_h_m=5.0,
        r_v_m=2.5,
        alpha_per_s=0.7,
        velocity_error_mps=0.0,
        neighbor_accel_max_mps2=0.0,
    )
    rng = np.random.default_rng(3)
    for _ in range(20):
        p = rng.normal(0, 20, 3)
        v = rng.normal(0, 4, 3)
        p_hat = p + rng.normal(0, 30, 3)
        v_hat = rng.normal(0, 4, 3)
        b, b_dot = 1.5, 0.3
        est = NeighborEstimates(p_hat[None, :], v_hat[None, :], np.array([b]), np.array([b_dot]))
        rows = barrier_rows(p, v, est, cfg, VEH)
        ratios: list[float] = []
        for _ in range(4):
            u = rng.normal(0, 5, 3)
            eps = 1e-5
            v_dot = (u - v) / VEH.tau_s if lag else np.zeros(3)
            p_dot = v if lag else u

            x = (p, v, p_hat, v_hat, b)
            x_dot = (p_dot, v_dot, v_hat, b_dot)
            h0 = _h_along(0.0, x, x_dot, cfg)
            hdot = (_h_along(eps, x, x_dot, cfg) - _h_along(-eps, x, x_dot, cfg)) / (2 * eps)
            assert rows.h[0] == pytest.approx(h0)
            lhs = float(rows.coef[0] @ u - rows.rhs[0])
            ratios.append(lhs / (hdot + cfg.alpha_per_s * h0))
        assert min(ratios) > 0
        assert float(np.ptp(ratios)) < 1e-4 * max(1.0, abs(float(np.mean(ratios))))


def test_distance_form_values_and_ellipsoid() -> None:
    cfg = BarrierConfig(r_h_m=10.0, r_v_m=5.0, lag_model=False)
    d = np.array([[6.0, 8.0, 0.0], [0.0, 0.0, 5.0]])
    assert q_distance(d, cfg) == pytest.approx([10.0, 10.0])  # both on the ellipsoid surface
    est = NeighborEstimates(-d, np.zeros((2, 3)), np.array([1.0, 0.0]), np.zeros(2))
    rows = barrier_rows(np.zeros(3), np.zeros(3), est, cfg, VEH)
    assert rows.h == pytest.approx([-1.0, 0.0])


def test_lag_form_is_more_conservative_when_closing() -> None:
    p, v = np.zeros(3), np.array([10.0, 0.0, 0.0])
    est = NeighborEstimates(
        np.array([[60.0, 0.0, 0.0]]), np.array([[-10.0, 0.0, 0.0]]), np.zeros(1), np.zeros(1)
    )
    kin = barrier_rows(p, v, est, BarrierConfig(lag_model=False), VEH)
    lag = barrier_rows(p, v, est, BarrierConfig(lag_model=True, brake_accel_mps2=2.0), VEH)
    # closing 20 m/s + ε_v 0.5: τ c + c²/(2 a) = 0.3·20.5 + 20.5²/4
    assert kin.h[0] - lag.h[0] == pytest.approx(0.3 * 20.5 + 20.5**2 / 4.0)


def test_invalid_and_coincident_inputs_stay_finite() -> None:
    p_hat = np.array([[np.nan, 0, 0], [0.0, 0.0, 0.0], [1e308, 1e308, 0.0]])
    est = NeighborEstimates(p_hat, np.zeros((3, 3)), np.array([0.0, 0.0, np.inf]), np.zeros(3))
    rows = barrier_rows(np.zeros(3), np.zeros(3), est, BarrierConfig(), VEH)
    assert rows.valid.tolist() == [False, True, False]
    assert np.all(np.isfinite(rows.coef)) and np.all(np.isfinite(rows.rhs))
    assert np.isfinite(rows.h[1]) and rows.h[1] < 0
    assert np.linalg.norm(rows.coef[1]) == pytest.approx(1.0)
