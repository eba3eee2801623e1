"""Observer bank: convergence, bounded weights, honest bound, rejection of bad reports."""

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config import EstimatorConfig, load_config
from companion.core.estimators import Imm, LearnedResidual, turn_transition, white_noise_accel_q
from companion.core.observer import EstimatorBank
from companion.core.report import SIGMAS_PER_ACCURACY, NeighborReport
from sim_bridge import intruders as im
from sim_bridge.reports import ReportGenerator
from sim_bridge.scenario import ReportModel, load_scenario, parse_scenario
from tools.bench import HINDSIGHT_PSDS, estimation_case, estimation_grid
from tools.demo import DEFAULT_CONFIG, DEFAULT_SCENARIO, run_observed
from tools.sitl import run_lockstep

FLIGHT_CFG = load_config(Path(__file__).resolve().parents[1] / "configs" / "companion.toml")


def _bank(**kw: object) -> EstimatorBank:
    return EstimatorBank(EstimatorConfig(**kw), velocity_error_mps=1.0, neighbor_accel_max_mps2=3.0)  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["nn", "kalman", "imm"])
@pytest.mark.parametrize("velocity_valid", [True, False])
def test_converges_on_noiseless_dense_reports(kind: str, velocity_valid: bool) -> None:
    """5 Hz noiseless reports (ADS-B quantisation ≈ 1 cm only). With velocity: a 20 m/s,
    300 m turn, errors < 0.3 m and 0.3 m/s. Position only (the paper's y = C z): a straight
    track, where the velocity must be inferred, errors < 0.1 m and 0.1 m/s."""
    if velocity_valid:
        truth: im.IntruderMotion = im.Turning(np.array([0.0, 0.0, -100.0]), 300.0, 20.0)
        tol_p, tol_v = 0.3, 0.3
    else:
        truth = im.Straight(np.array([0.0, 0.0, -100.0]), np.array([18.0, -7.0, 0.5]))
        tol_p, tol_v = 0.1, 0.1
    gen = ReportGenerator("T", ReportModel(rate_hz=5.0, velocity_valid=velocity_valid))
    bank = _bank(kind=kind)
    p_err, v_err = [], []
    for k in range(1201):
        t = k * 0.05
        for rep in gen.poll(t, truth.p_ned_m, truth.v_ned_mps):
            assert bank.ingest(rep, t).accepted
        _, est = bank.step(t)
        if t > 40.0:
            p_err.append(float(np.linalg.norm(est.p_ned_m[0] - truth.p_ned_m)))
            v_err.append(float(np.linalg.norm(est.v_ned_mps[0] - truth.v_ned_mps)))
        truth.step(0.05)
    assert max(p_err) < tol_p
    assert max(v_err) < tol_v


@pytest.mark.slow
def test_weights_stay_bounded_under_noise_for_10000_s() -> None:
    # No dead zone: every noisy innovation drives the gradient, as in the paper's law.
    cfg = EstimatorConfig(kind="nn", weight_max=5.0, dead_zone=0.0, learning_rate=2.0)
    bank = EstimatorBank(cfg, 1.0, 3.0)
    truth = im.RandomAccel(np.zeros(3), np.array([10.0, 0, 0]), 1.5, 3.0, 25.0, seed=3)
    gen = ReportGenerator(
        "R", ReportModel(rate_hz=1.0, pos_noise_m=5.0, vel_noise_mps=1.0, dropout=0.2, seed=9)
    )
    worst = 0.0
    for k in range(10_001):
        t = float(k)
        for rep in gen.poll(t, truth.p_ned_m, truth.v_ned_mps):
            bank.ingest(rep, t)
        _, est = bank.step(t)
        assert np.all(np.isfinite(est.p_ned_m)) and np.all(np.isfinite(est.bound_m))
        worst = max(worst, bank.weight_norms().get("R", 0.0))
        truth.step(1.0)
    assert worst <= 5.0 + 1e-9
    assert worst > 0.0  # it did learn something
    assert bank.accepted > 7000


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["kalman", "imm"])
def test_default_bound_coverage_floor_on_seeded_set(kind: str) -> None:
    """≥ 99.5 % of ticks have true error ≤ b in every case of the benchmark's seeded set
    (default bound; true error from the simulated truth, hidden latency included)."""
    worst = 1.0
    for motion, model, seed in estimation_grid():
        cfg = EstimatorConfig(kind=kind)  # type: ignore[arg-type]
        row = estimation_case(cfg, motion, model, 1.0, 3.0, 60.0, seed=seed)
        worst = min(worst, row["coverage"])
    assert worst >= 0.995


@pytest.mark.parametrize("speed", [30.0, 60.0])
def test_bound_covers_latency_that_tslc_hides(speed: float) -> None:
    """ADS-B `tslc` has whole-second resolution: 0.9 s of latency reads as 0. Dated as the
    decoder dates it (the middle of the hidden second, ± 0.5 s in the bound) the bound
    covers the true error; dated at arrival with no such term it did not (0.36 at 30 m/s,
    0.00 at 60 m/s before)."""
    truth = im.Straight(np.array([0.0, 0.0, -300.0]), np.array([speed, 0.0, 0.0]))
    model = ReportModel(rate_hz=1.0, latency_s=0.9, pos_noise_m=3.0, seed=4)

    def coverage(hidden_term: bool) -> float:
        bank = _bank(kind="kalman")
        t0 = truth.p_ned_m.copy()
        motion = im.Straight(t0, truth.v_ned_mps.copy())
        gen_k = ReportGenerator("X", model, 0)
        hits: list[bool] = []
        for k in range(601):
            t = k * 0.1
            for rep in gen_k.poll(t, motion.p_ned_m, motion.v_ned_mps):
                tslc = math.floor(t - rep.t_s)
                dated = dataclasses.replace(
                    rep,
                    t_s=t - tslc - (0.5 if hidden_term else 0.0),
                    time_uncertainty_s=0.5 if hidden_term else 0.0,
                )
                bank.ingest(dated, t)
            ids, est = bank.step(t)
            if ids and t > 5.0:
                hits.append(
                    float(np.linalg.norm(est.p_ned_m[0] - motion.p_ned_m)) <= est.bound_m[0]
                )
            motion.step(0.1)
        return float(np.mean(hits))

    assert coverage(hidden_term=True) >= 0.999
    assert coverage(hidden_term=False) < 0.5


@pytest.mark.parametrize("speed", [30.0, 60.0])
def test_the_hidden_latency_lies_along_the_velocity(speed: float) -> None:
    """The latency `tslc` hides moves the report along the neighbor's velocity: the bound
    states that part as L = δt v̂ (`latency_ned_m`), so along a direction m the error is
    within b − ‖L‖ + |m·L| (the half-plane candidates' bound). Covered on every one of 16
    horizontal directions with 0.9 s of real latency; across the track that bound is
    smaller than b by about δt·speed (15 m at 30 m/s)."""
    model = ReportModel(rate_hz=1.0, latency_s=0.9, pos_noise_m=3.0, seed=4)
    motion = im.Straight(np.array([0.0, 0.0, -300.0]), np.array([speed, 0.0, 0.0]))
    az = 2.0 * np.pi * np.arange(16) / 16
    dirs = np.stack((np.cos(az), np.sin(az), np.zeros(16)), axis=1)
    bank = _bank(kind="kalman")
    gen = ReportGenerator("X", model, 0)
    hits, gain = [], []
    for k in range(601):
        t = k * 0.1
        for rep in gen.poll(t, motion.p_ned_m, motion.v_ned_mps):
            tslc = math.floor(t - rep.t_s)
            bank.ingest(dataclasses.replace(rep, t_s=t - tslc - 0.5, time_uncertainty_s=0.5), t)
        ids, est = bank.step(t)
        if ids and t > 5.0:
            assert est.latency_ned_m is not None
            lat = est.latency_ned_m[0]
            b_m = est.bound_m[0] - np.linalg.norm(lat) + np.abs(dirs @ lat)
            hits.append(np.abs(dirs @ (motion.p_ned_m - est.p_ned_m[0])) <= b_m)
            gain.append(est.bound_m[0] - b_m[4])  # m = east, across the track
        motion.step(0.1)
    assert np.mean(hits, axis=0).min() >= 0.999
    assert np.median(gain) == pytest.approx(0.5 * speed, rel=0.05)


def test_a_speed_bound_caps_the_hidden_latency_of_a_track_whose_velocity_is_unknown() -> None:
    """Position-only reports of a neighbor at 12 m/s, 0.99 s of real latency (the edge of
    the second `tslc` hides, dated at its middle), fed to two banks, one told the source's
    speed bound V = 13 m/s: at the first report its hidden-latency term is δt V = 6.5 m
    instead of δt k σ_V of the velocity prior (20 m), so its bound is 13.5 m smaller, with no
    part along the (unknown) velocity; it still holds the truth at every tick."""
    model = ReportModel(rate_hz=1.0, latency_s=0.99, pos_noise_m=3.0, velocity_valid=False, seed=4)
    motion = im.Straight(np.array([0.0, 0.0, -300.0]), np.array([12.0, 0.0, 0.0]))
    banks = {v: _bank(kind="imm") for v in (13.0, None)}
    gen = ReportGenerator("X", model, 0)
    covered: list[bool] = []
    first: list[float] = []
    for k in range(601):
        t = k * 0.1
        for rep in gen.poll(t, motion.p_ned_m, motion.v_ned_mps):
            tslc = math.floor(t - rep.t_s)
            dated = dataclasses.replace(rep, t_s=t - tslc - 0.5, time_uncertainty_s=0.5)
            for v, bank in banks.items():
                bank.ingest(dataclasses.replace(dated, speed_max_mps=v), t)
            if not first:
                ests = [bank.step(t)[1] for bank in banks.values()]
                first = [float(e.bound_m[0]) for e in ests]
                assert ests[0].latency_ned_m is not None
                assert not ests[0].latency_ned_m[0].any()
        ids, est = banks[13.0].step(t)
        if ids:
            covered.append(np.linalg.norm(motion.p_ned_m - est.p_ned_m[0]) <= est.bound_m[0])
        motion.step(0.1)
    assert first[1] - first[0] == pytest.approx(0.5 * 4.0 * 10.0 - 0.5 * 13.0)
    assert np.mean(covered) >= 0.999


def test_paper_bound_is_innovation_over_sqrt_gamma() -> None:
    bank = _bank(kind="kalman", bound="paper", gamma=4.0)
    bank.ingest(NeighborReport("a", 0.0, np.zeros(3), np.array([1.0, 0, 0]), 1.0), 0.0)
    bank.step(1.0)
    bank.ingest(
        NeighborReport("a", 1.0, np.array([3.0, 0.0, 0.0]), np.array([1.0, 0, 0]), 1.0), 1.0
    )
    _, est = bank.step(1.0)
    assert est.bound_m[0] == pytest.approx(2.0 / 2.0)  # innovation 2 m, √γ = 2
    assert est.bound_rate_mps[0] == 0.0


def test_default_bound_grows_with_age() -> None:
    bank = _bank(kind="kalman", bound_sigmas=0.0)
    bank.ingest(NeighborReport("a", 0.0, np.zeros(3), np.zeros(3), 2.0), 0.0)
    _, e0 = bank.step(0.0)
    _, e2 = bank.step(2.0)
    assert e0.bound_m[0] == pytest.approx(0.0)
    assert e2.bound_m[0] == pytest.approx(1.0 * 2.0 + 0.5 * 3.0 * 4.0)
    assert e2.bound_rate_mps[0] == pytest.approx(1.0 + 3.0 * 2.0)
    assert e2.bound_accel_mps2[0] == pytest.approx(3.0)
    with_cov = _bank(kind="kalman", bound_sigmas=3.0)
    with_cov.ingest(NeighborReport("a", 0.0, np.zeros(3), np.zeros(3), 2.0), 0.0)
    _, e = with_cov.step(0.0)
    # initial covariance: σ = accuracy / 2.448 per axis (95 % horizontal radius) → 3 σ
    assert e.bound_m[0] == pytest.approx(3.0 * 2.0 / SIGMAS_PER_ACCURACY)


def test_kalman_noise_is_the_generators_noise() -> None:
    """The baseline's R is the simulator's noise: a report of σ = 3 m per axis and 0.5 m/s
    states 95 % radii that the filter turns back into exactly those σ."""
    gen = ReportGenerator("X", ReportModel(rate_hz=1.0, pos_noise_m=3.0, vel_noise_mps=0.5))
    reps = gen.poll(1.0, np.zeros(3), np.array([10.0, 0.0, 0.0]))
    bank = _bank(kind="kalman")
    assert bank.ingest(reps[0], 1.0).accepted
    cov = bank.covariance("X")
    assert np.diag(cov)[:3] == pytest.approx([9.0] * 3)
    assert np.diag(cov)[3:] == pytest.approx([0.25] * 3)


@pytest.mark.parametrize(
    "motion,expect_on",
    [
        (im.Straight(np.zeros(3), np.array([20.0, 5.0, 0.0])), False),
        (im.Turning(np.zeros(3), 150.0, 20.0), True),
    ],
    ids=["white-noise", "biased-model"],
)
def test_learning_gate(motion: im.IntruderMotion, expect_on: bool) -> None:
    """Learning is switched on by a bias in the innovations, not by noise: a straight
    flight under 3 m white noise never opens the gate; a 2.7 m/s² turn, which the constant
    velocity model gets consistently wrong, keeps it open."""
    gen = ReportGenerator("X", ReportModel(rate_hz=1.0, pos_noise_m=3.0, velocity_valid=False))
    bank = _bank(kind="kalman")
    on: list[bool] = []
    for k in range(1200):
        t = k * 0.1
        for rep in gen.poll(t, motion.p_ned_m, motion.v_ned_mps):
            assert bank.ingest(rep, t).accepted
            if t > 10.0:
                on.append(bank.learning("X"))
        bank.step(t)
        motion.step(0.1)
    share = float(np.mean(on))
    assert share > 0.9 if expect_on else share == 0.0


def test_bad_reports_rejected_with_reasons() -> None:
    bank = _bank(kind="nn", max_speed_mps=300.0)
    ok = NeighborReport("a", 10.0, np.array([0.0, 0.0, -50.0]), np.array([10.0, 0, 0]), 5.0)
    assert bank.ingest(ok, 10.0).accepted
    bank.step(10.0)
    cases = {
        "non-finite position or time": NeighborReport("a", 11.0, np.array([np.nan, 0, 0])),
        "non-finite velocity": NeighborReport("a", 11.0, np.zeros(3), np.array([0, np.inf, 0])),
        "out of order or duplicate": NeighborReport("a", 9.0, np.array([1.0, 0, -50])),
        "future time stamp": NeighborReport("a", 20.0, np.array([100.0, 0.0, -50.0])),
        "invalid accuracy": NeighborReport("a", 11.0, np.zeros(3), None, -1.0),
        "invalid speed bound": NeighborReport("a", 11.0, np.zeros(3), speed_max_mps=math.nan),
    }
    for reason, rep in cases.items():
        res = bank.ingest(rep, 11.0)
        assert not res.accepted and res.reason == reason
        assert bank.rejected[reason] == 1
    huge = NeighborReport("a", 11.0, np.zeros(3), None, 1e160)  # finite, but σ² overflows
    assert bank.ingest(huge, 11.0).reason == "invalid accuracy"
    dup = NeighborReport("a", 10.0, np.array([0.0, 0.0, -50.0]))  # same id, same time
    assert bank.ingest(dup, 11.0).reason == "out of order or duplicate"
    ids, est = bank.step(11.0)
    assert ids == ["a"] and np.all(np.isfinite(est.p_ned_m))
    assert est.p_ned_m[0] == pytest.approx([10.0, 0.0, -50.0], abs=0.02)


def test_duplicated_address_is_tracked_as_two_aircraft() -> None:
    """Two aircraft under one ICAO address: both tracked (a, a~2); a third far position
    is a third track; one more is refused; a split without a second report is dropped."""
    bank = _bank(kind="nn", max_speed_mps=50.0)
    for k in range(10):
        t = float(k)
        east = NeighborReport("a", t, np.array([10.0 * t, 0.0, -50.0]), np.array([10.0, 0, 0]), 3.0)
        west = NeighborReport("a", t + 0.1, np.array([-10.0 * t, 300.0, -50.0]), None, 3.0)
        assert bank.ingest(east, t + 0.2).accepted
        assert bank.ingest(west, t + 0.2).accepted
    ids, est = bank.step(9.2)
    assert ids == ["a", "a~2"]
    assert est.p_ned_m[0] == pytest.approx([92.0, 0.0, -50.0], abs=2.0)
    assert est.p_ned_m[1] == pytest.approx([-91.0, 300.0, -50.0], abs=3.0)
    assert bank.rejected["split track (duplicated address?)"] == 1
    glitch = NeighborReport("a", 9.3, np.array([0.0, -900.0, -50.0]), None, 3.0)
    assert bank.ingest(glitch, 9.3).accepted  # a~3
    far = NeighborReport("a", 9.4, np.array([0.0, 900.0, 500.0]), None, 3.0)
    assert bank.ingest(far, 9.4).reason == "implausible jump"
    for k in range(10, 14):
        t = float(k)
        bank.ingest(NeighborReport("a", t, np.array([10.0 * t, 0.0, -50.0]), None, 3.0), t)
        bank.ingest(NeighborReport("a", t + 0.1, np.array([-10.0 * t, 300.0, -50.0])), t + 0.1)
    ids, _ = bank.step(13.2)
    assert ids == ["a", "a~2"]  # the glitch had no second report within 3 s


def test_tracks_created_and_retired() -> None:
    bank = _bank(kind="kalman", retire_after_s=5.0, max_tracks=2)
    for ident in ("a", "b"):
        assert bank.ingest(NeighborReport(ident, 0.0, np.zeros(3)), 0.0).accepted
    assert bank.ingest(NeighborReport("c", 0.0, np.zeros(3)), 0.0).reason == "too many tracks"
    ids, _ = bank.step(4.0)
    assert ids == ["a", "b"]
    assert bank.ingest(NeighborReport("b", 4.0, np.zeros(3)), 4.0).accepted
    ids, _ = bank.step(7.0)
    assert ids == ["b"] and bank.retired == 1
    assert bank.ingest(NeighborReport("c", 7.0, np.zeros(3)), 7.0).accepted


def test_paper_scenario_full_method() -> None:
    cfg = load_config(DEFAULT_CONFIG)
    assert cfg.estimator.kind == "nn"
    sc = load_scenario(DEFAULT_SCENARIO)
    rec, bank = run_observed(sc, cfg)
    s = rec.summary()
    assert s["reached_goal"] and s["violations"] == 0
    # h_i evaluated on the *true* positions (distance form, no bound) stays positive.
    true_h = rec.protection_m - cfg.barrier.r_h_m
    assert np.all(true_h > 0)
    err = rec.estimation_error_m
    n = len(err)
    assert np.nanmean(err[: n // 10]) > np.nanmean(err[n // 2 :])
    assert s["bound_coverage"] >= 0.99
    assert bank.accepted > 100 and not bank.rejected
    assert math.isfinite(s["min_true_separation_m"])
    kalman = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, kind="kalman"))
    rec_k, _ = run_observed(sc, kalman)
    assert rec_k.summary()["violations"] == 0


def test_a_report_that_falsifies_the_prior_drops_the_previous_ball() -> None:
    """The barrier may use the ball from before the last report only if that report was
    consistent with it; a report far outside it (a second aircraft under the same address,
    150 m away but inside the association gate) drops it."""
    bank = _bank(kind="kalman")
    for k in range(5):
        t = float(k)
        rep = NeighborReport("a", t, np.array([10.0 * t, 0.0, -50.0]), np.array([10.0, 0, 0]), 3.0)
        assert bank.ingest(rep, t).accepted
        _, est = bank.step(t)
    assert est.previous is not None and np.isfinite(est.previous.bound_m[0])  # consistent
    twin = NeighborReport("a", 5.0, np.array([50.0, 150.0, -50.0]), np.array([0, 10.0, 0]), 3.0)
    assert bank.ingest(twin, 5.0).accepted
    _, est = bank.step(5.0)
    assert est.previous is not None and np.isnan(est.previous.bound_m[0])


def test_gnss_like_bias_in_the_report_model() -> None:
    """The simulator's slowly varying error: stationary σ per axis as configured, correlated
    over its time constant (a report 1 s later is nearly the same, 300 s later unrelated),
    the white noise of the seed unchanged, and the stated accuracy the whole error's."""
    still = np.zeros(3)
    white = ReportModel(rate_hz=1.0, pos_noise_m=0.0, seed=3)
    biased = dataclasses.replace(white, bias_m=4.0, bias_tau_s=60.0)
    gen = ReportGenerator("X", biased, 0)
    errs = np.array([r.p_ned_m for t in range(20_000) for r in gen.poll(float(t), still, still)])
    assert errs.std(axis=0) == pytest.approx([4.0, 4.0, 4.0], rel=0.15)
    lag1 = np.mean([np.corrcoef(errs[:-1, i], errs[1:, i])[0, 1] for i in range(3)])
    lag300 = np.mean([np.corrcoef(errs[:-300, i], errs[300:, i])[0, 1] for i in range(3)])
    assert lag1 == pytest.approx(math.exp(-1 / 60), abs=0.02) and abs(lag300) < 0.1
    noisy = dataclasses.replace(white, pos_noise_m=3.0)
    [a] = ReportGenerator("X", noisy, 0).poll(1.0, still, still)
    [b] = ReportGenerator("X", dataclasses.replace(noisy, bias_m=4.0), 0).poll(1.0, still, still)
    [c] = ReportGenerator("X", biased, 0).poll(1.0, still, still)  # the bias alone
    assert not np.allclose(a.p_ned_m, b.p_ned_m)  # the bias is added to the same white noise
    assert b.p_ned_m == pytest.approx(a.p_ned_m + c.p_ned_m, abs=0.02)
    assert ReportGenerator("X", dataclasses.replace(noisy, bias_m=4.0), 0).accuracy_m == (
        pytest.approx(SIGMAS_PER_ACCURACY * 5.0)  # ... and stated: √(3² + 4²) = 5 m σ
    )


@pytest.mark.slow
def test_bound_covers_gnss_like_bias_only_when_told_its_share() -> None:
    """Reports with 3 m white noise and a 3 m, 60 s bias (half the stated variance): a bound
    that takes every error as white misses the true error (no filtering averages a bias
    out); with `bias_share` = 0.5 it covers it on every seeded case (truth from the
    simulated motion)."""
    cases = [c for c in estimation_grid(rates=(5.0,), bias_m=3.0) if c[1].pos_noise_m > 0]

    def worst(share: float) -> float:
        cfg = EstimatorConfig(bias_share=share)
        return min(
            float(estimation_case(cfg, motion, model, 1.0, 3.0, 120.0, seed=seed)["coverage"])
            for motion, model, seed in cases
        )

    assert worst(0.0) < 0.99
    assert worst(0.5) >= 0.999


@pytest.mark.parametrize("kind", ["kalman", "nn", "imm"])
def test_pressure_altitude_offset_is_covered_vertically_only(kind: str) -> None:
    """A pressure altitude 25 m above the truth (a QNH error), stated as at most 30 m: the
    whole bound b covers the 3-D error and b − b_v the horizontal error on every tick (truth
    from the simulated motion, a 300 m turn at 1 Hz with 3 m noise); stated as nothing,
    the offset is outside the bound (no filtering averages it out)."""
    truth = im.Turning(np.array([0.0, 0.0, -100.0]), 300.0, 15.0)
    model = ReportModel(
        rate_hz=1.0, pos_noise_m=3.0, vel_noise_mps=0.3, altitude_type="pressure",
        altitude_offset_m=25.0, seed=5,
    )  # fmt: skip

    def run(stated_m: float) -> tuple[float, float, float]:
        bank, gen = _bank(kind=kind), ReportGenerator("P", model, 0)
        motion = im.Turning(truth.p_ned_m.copy(), 300.0, 15.0)
        full, hor, vert = [], [], []
        for k in range(1201):
            t = k * 0.05
            for rep in gen.poll(t, motion.p_ned_m, motion.v_ned_mps):
                bank.ingest(dataclasses.replace(rep, altitude_error_m=stated_m), t)
            ids, est = bank.step(t)
            if ids and t > 3.0:
                e = est.p_ned_m[0] - motion.p_ned_m
                b_v = 0.0 if est.vertical_m is None else float(est.vertical_m[0])
                full.append(float(np.linalg.norm(e)) <= est.bound_m[0])
                hor.append(float(np.linalg.norm(e[:2])) <= est.bound_m[0] - b_v)
                vert.append(b_v)
            motion.step(0.05)
        return float(np.mean(full)), float(np.mean(hor)), float(np.mean(vert))

    full, hor, vert = run(30.0)
    assert full == 1.0 and hor == 1.0 and vert == pytest.approx(30.0)
    assert run(0.0)[0] < 0.5


def test_an_altitude_offset_tilts_into_the_horizontal_with_distance() -> None:
    """An altitude error lies along the neighbor's local vertical: D = 20 km from the origin
    it has up to 150 m × D / R ≈ 0.47 m of horizontal part in the origin's NED frame, which
    the horizontal bound b − b_v must hold; at the origin it has none."""
    near, far = _bank(kind="kalman"), _bank(kind="kalman")
    for bank, north in ((near, 0.0), (far, 20_000.0)):
        rep = NeighborReport("r", 0.0, np.array([north, 0.0, -100.0]), np.zeros(3), 10.0)
        bank.ingest(dataclasses.replace(rep, altitude_error_m=150.0), 0.0)
    (_, e_near), (_, e_far) = near.step(0.0), far.step(0.0)
    assert e_near.vertical_m is not None and e_far.vertical_m is not None
    assert e_near.vertical_m[0] == e_far.vertical_m[0] == 150.0
    tilt = (e_far.bound_m[0] - e_far.vertical_m[0]) - (e_near.bound_m[0] - e_near.vertical_m[0])
    assert tilt == pytest.approx(150.0 * 20_000.0 / 6_335_439.0)  # sin θ ≤ θ = D / R_min


def _filterpy_imm(cfg: EstimatorConfig, sigma_m: float, sigma_v_mps: float, v0: Any) -> Any:
    """filterpy's IMM with the bank's R, first-report covariance (velocity `v0`, or None for
    position-only reports) and five models on the state [p, v, a_h] (quiet CV, CV, turns at
    ±ω north to east, continuous white-noise acceleration; a horizontal constant
    acceleration with white jerk, its first a_h of σ 1 m/s²): the yardstick written by
    someone else (`_filterpy_models` gives each model's F and Q)."""
    from filterpy.kalman import IMMEstimator, KalmanFilter

    filters = []
    for j in range(5):
        kf = KalmanFilter(dim_x=8, dim_z=3 if v0 is None else 6)
        kf.x = np.concatenate([np.zeros(3), np.zeros(3) if v0 is None else v0, np.zeros(2)])
        v_sd = cfg.speed_scale_mps if v0 is None else sigma_v_mps
        kf.P = np.diag([sigma_m**2] * 3 + [v_sd**2] * 3 + [1.0 if j == 4 else 0.0] * 2)
        H = np.hstack([np.eye(3), np.zeros((3, 5))]) if v0 is None else np.eye(6, 8)
        kf.H = H
        kf.R = (
            np.eye(3) * sigma_m**2
            if v0 is None
            else np.diag([sigma_m**2] * 3 + [sigma_v_mps**2] * 3)
        )
        filters.append(kf)
    return IMMEstimator(filters, np.array([0.35, 0.35, 0.1, 0.1, 0.1]), np.eye(5))


def _filterpy_models(cfg: EstimatorConfig, dt: float) -> list[tuple[Any, Any]]:
    """(F, Q) of the five models over dt on [p, v, a_h]: the constant-velocity and turn
    models' from `turn_transition` and `white_noise_accel_q` (tested apart), the
    acceleration model's written out from the textbook white-jerk form."""
    omega = math.radians(cfg.imm_turn_rate_dps)
    out = []
    psds = (cfg.imm_quiet_accel_psd, cfg.kalman_accel_psd, *[cfg.imm_turn_accel_psd] * 2)
    for om, psd in zip((0.0, 0.0, omega, -omega), psds, strict=True):
        F, Q = np.zeros((8, 8)), np.zeros((8, 8))
        F[:6, :6], Q[:6, :6] = turn_transition(om, dt), psd * white_noise_accel_q(dt)
        out.append((F, Q))
    F, Q = np.eye(8), np.zeros((8, 8))
    for p, v, a in ((0, 3, 6), (1, 4, 7)):
        F[p, v], F[p, a], F[v, a] = dt, 0.5 * dt * dt, dt
        blk = cfg.imm_jerk_psd * np.array(
            [[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2],
             [dt**3 / 6, dt**2 / 2, dt]]
        )  # fmt: skip
        Q[np.ix_((p, v, a), (p, v, a))] = blk
    F[2, 5] = dt
    Q[np.ix_((2, 5), (2, 5))] = cfg.imm_quiet_accel_psd * np.array(
        [[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]
    )
    out.append((F, Q))
    return out


@pytest.mark.parametrize("velocity_valid", [True, False])
def test_the_imm_is_filterpys_imm_on_the_same_reports(velocity_valid: bool) -> None:
    """Kind "imm" against filterpy's IMMEstimator given the same models, switching, R and
    first covariance, on one seeded turning track with noisy reports (position and
    velocity, or position only) at irregular intervals: the combined state, covariance and
    model probabilities agree after every report (to 1e-8: Joseph form both, summation
    order aside). The switching is per second: over 0.7-1.3 s intervals it differs per
    report, and filterpy is given the bank's."""
    cfg = EstimatorConfig(kind="imm")
    bank = EstimatorBank(cfg, 1.0, 3.0)
    acc, v_acc = 15.0, 2.0
    sigma, sigma_v = acc / SIGMAS_PER_ACCURACY, v_acc / SIGMAS_PER_ACCURACY
    imm: Any = None
    truth = im.Turning(np.array([0.0, 0.0, -100.0]), 300.0, 20.0)
    gen = np.random.default_rng(7)
    t_last, origin = 0.0, None
    for k in range(80):
        t = k + 0.3 * gen.uniform()
        truth.step(t - t_last)
        p = truth.p_ned_m + gen.normal(0.0, sigma, 3)
        v = truth.v_ned_mps + gen.normal(0.0, sigma_v, 3) if velocity_valid else None
        rep = NeighborReport("X", t, p, v, acc, velocity_accuracy_mps=v_acc)
        assert bank.ingest(rep, t).accepted
        if origin is None:
            origin, imm = p.copy(), _filterpy_imm(cfg, sigma, sigma_v, v)
        else:
            dt = t - t_last
            for kf, (F, Q) in zip(imm.filters, _filterpy_models(cfg, dt), strict=True):
                kf.F, kf.Q = F, Q
            imm.M = _imm(bank).switching(dt)
            imm._compute_mixing_probabilities()  # filterpy mixes with the M of the last update
            imm.predict()
            imm.update(p - origin if v is None else np.concatenate([p - origin, v]))
        t_last = t
        z, cov, mu = bank.imm_state("X")
        z[:3] -= origin
        np.testing.assert_allclose(z, imm.x[:6], rtol=0.0, atol=1e-8)
        np.testing.assert_allclose(cov, imm.P[:6, :6], rtol=0.0, atol=1e-8)
        np.testing.assert_allclose(mu, imm.mu, rtol=0.0, atol=1e-10)


def _imm(bank: EstimatorBank) -> Imm:
    assert isinstance(bank.est, Imm)
    return bank.est


def test_the_imm_switches_per_second_not_per_report() -> None:
    """Over one second a model stays in force with p = `imm_stay_per_s` whatever the report
    rate: five 0.2 s switchings compose to one 1 s switching (a Markov chain's semigroup),
    and a tiny interval still has every entry positive (no predicted probability of 0)."""
    est = _imm(_bank(kind="imm", imm_stay_per_s=0.9))
    one = est.switching(1.0)
    assert one[0, 0] == pytest.approx(0.9) and one[0, 1] == pytest.approx(0.1 / 4)
    np.testing.assert_allclose(np.linalg.matrix_power(est.switching(0.2), 5), one)
    tiny = est.switching(1e-12)
    assert np.all(tiny > 0.0) and np.allclose(tiny.sum(axis=1), 1.0)


@pytest.mark.slow
def test_the_imm_flies_straight_as_well_as_a_kalman_filter_tuned_in_hindsight() -> None:
    """Straight flight at 1 Hz with 3 m noise, with and without velocity, 0.9 s latency:
    the IMM's quiet constant-velocity model brings its one-report-ahead error within 10 %
    of the CV Kalman filter whose PSD was chosen, with the truth in hand, as the best of
    HINDSIGHT_PSDS on these cases (without the quiet model, the IMM was 1.5× it)."""
    cases = estimation_grid(
        rates=(1.0,), latencies=(0.0, 0.9), noises=(3.0,), motions=("straight",)
    )

    def err(cfg: EstimatorConfig) -> float:
        return float(
            np.mean(
                [
                    estimation_case(cfg, m, r, 1.0, 3.0, 120.0, seed=s)["pred_err_m"]
                    for m, r, s in cases
                ]
            )
        )

    tuned = min(err(EstimatorConfig(kind="kalman", kalman_accel_psd=q)) for q in HINDSIGHT_PSDS)
    assert err(EstimatorConfig(kind="imm")) <= 1.10 * tuned


@pytest.mark.slow
@pytest.mark.parametrize("rate_hz", [1.0, 5.0])
def test_the_imm_predicts_a_figure_eight_better_than_a_kalman_filter_tuned_in_hindsight(
    rate_hz: float,
) -> None:
    """The figure-eight (a Lissajous at up to 15 m/s and 1.5 m/s²: speed and turn rate
    changing all the time), reports with 3 m noise or none, with and without velocity, at
    0 or 0.9 s latency: the IMM's horizontal constant-acceleration model brings its
    one-report-ahead error to at most 0.90× that of the CV Kalman filter whose PSD was
    chosen, with the truth in hand, as the best of HINDSIGHT_PSDS on these cases, with its
    bound holding the truth at every tick (issue 35; without that model 0.999× at 1 Hz and
    0.972× at 5 Hz, with it 0.79× and 0.82×)."""
    cases = estimation_grid(rates=(rate_hz,), motions=("figure_eight",))

    def rows(cfg: EstimatorConfig) -> list[dict[str, Any]]:
        return [estimation_case(cfg, m, r, 1.0, 3.0, 120.0, seed=s) for m, r, s in cases]

    def err(rs: list[dict[str, Any]]) -> float:
        return float(np.mean([r["pred_err_m"] for r in rs]))

    tuned = min(
        err(rows(EstimatorConfig(kind="kalman", kalman_accel_psd=q))) for q in HINDSIGHT_PSDS
    )
    imm = rows(EstimatorConfig(kind="imm"))
    assert err(imm) <= 0.90 * tuned
    assert min(r["coverage"] for r in imm) >= 0.999


@pytest.mark.parametrize("clockwise", [True, False])
def test_the_imm_finds_the_turn_and_keeps_the_barriers_assumption(clockwise: bool) -> None:
    """A 300 m turn at 20 m/s (3.8°/s), position-only reports with 3 m noise at 1 Hz: the
    model turning the same way (ω > 0 is north to east, clockwise seen from above) carries
    most of the probability over the last minute, the estimate between reports has â = 0
    and b̈ = a_max (the barrier's A2 as for the Kalman filter), and the IMM's
    one-report-ahead prediction beats the CV Kalman filter's by 20 % or more."""
    truth = im.Turning(np.array([0.0, 0.0, -100.0]), 300.0, 20.0, clockwise=clockwise)
    model = ReportModel(rate_hz=1.0, pos_noise_m=3.0, velocity_valid=False, seed=3)
    gen = ReportGenerator("T", model, 0)
    banks = {kind: _bank(kind=kind) for kind in ("imm", "kalman")}
    pred_err: dict[str, list[float]] = {kind: [] for kind in banks}
    mu_turn: list[float] = []
    for k in range(1201):
        t = k * 0.1
        for rep in gen.poll(t, truth.p_ned_m, truth.v_ned_mps):
            for kind, bank in banks.items():
                ahead = bank.predict_position("T", t)
                if ahead is not None and t > 20.0:
                    pred_err[kind].append(float(np.linalg.norm(ahead - truth.p_ned_m)))
                assert bank.ingest(rep, t).accepted
            if t > 60.0:
                mu_turn.append(float(banks["imm"].imm_state("T")[2][2 if clockwise else 3]))
        _, est = banks["imm"].step(t)
        assert np.all(est.a_ned_mps2 == 0.0) and np.all(est.bound_accel_mps2 == 3.0)
        truth.step(0.1)
    assert np.mean(mu_turn) > 0.8
    assert np.mean(pred_err["imm"]) < 0.8 * np.mean(pred_err["kalman"])


def _rep(
    t: float, p: list[float], v: list[float] | None, speed_max: float | None
) -> NeighborReport:
    vel = None if v is None else np.array(v)
    return NeighborReport("a", t, np.array(p), vel, 5.0, speed_max_mps=speed_max)


@pytest.mark.parametrize("kind", ["kalman", "imm", "nn"])
def test_the_reachable_ball_holds_a_neighbor_at_its_speed_bound_and_stops_accelerating(
    kind: str,
) -> None:
    """Tightest case: after its last report the neighbor flies at exactly its speed bound
    V = 13 m/s, straight away from where it was reported, so it stays on the reachable
    ball's surface less the report's error. That ball grows at V and no faster (b̈ = 0,
    still: v̂ = â = 0); after a long silence it is the smaller one (the kinematic ball's
    rate reaches V after (V − e_v)/a_max s and its radius later)."""
    bank = _bank(kind=kind, retire_after_s=60.0)
    for k in range(6):  # reports at 1 Hz of an aircraft flying 10 m/s north
        t = float(k)
        assert bank.ingest(_rep(t, [10.0 * t, 0.0, -50.0], [10.0, 0.0, 0.0], 13.0), t).accepted
        bank.step(t)
    p0 = np.array([50.0, 0.0, -50.0])
    away = np.array([0.6, 0.8, 0.0])  # then 13 m/s in another direction, at once
    smaller_at = None
    for k in range(1, 301):
        age = 0.1 * k
        _, est = bank.step(5.0 + age)
        reach = est.reach
        assert reach is not None
        truth = p0 + 13.0 * age * away
        assert np.linalg.norm(truth - reach.p_ned_m[0]) <= reach.bound_m[0]
        assert reach.p_ned_m[0] == pytest.approx(p0, abs=5.0)  # the estimate at the report
        assert np.all(reach.v_ned_mps[0] == 0.0) and np.all(reach.a_ned_mps2[0] == 0.0)
        assert reach.bound_rate_mps[0] == 13.0 and reach.bound_accel_mps2[0] == 0.0
        if smaller_at is None and reach.bound_m[0] < est.bound_m[0]:
            smaller_at = age
    assert smaller_at is not None and smaller_at < 15.0
    _, est = bank.step(35.0)  # 30 s of silence: the kinematic ball is far larger
    assert est.reach is not None and est.reach.bound_m[0] < 0.5 * est.bound_m[0]


def test_the_reachable_ball_is_the_smaller_from_a_first_report_without_velocity() -> None:
    """A track born from a position alone: its velocity prior (k σ_V = 40 m/s) makes the
    kinematic ball grow at 40 m/s, the reachable ball at the source's speed bound."""
    bank = EstimatorBank(EstimatorConfig(kind="imm"), 1.0, 1.5)
    assert bank.ingest(_rep(0.0, [100.0, 0.0, -50.0], None, 13.0), 0.0).accepted
    _, est = bank.step(1.0)
    assert est.reach is not None
    assert est.bound_rate_mps[0] > 30.0 and est.reach.bound_rate_mps[0] == 13.0
    assert est.reach.bound_m[0] < est.bound_m[0] - 20.0


def test_without_a_speed_bound_there_is_no_reachable_ball() -> None:
    bank = _bank(kind="kalman")
    bank.ingest(_rep(0.0, [0.0, 0.0, -50.0], [10.0, 0.0, 0.0], None), 0.0)
    _, est = bank.step(1.0)
    assert est.reach is None and est.previous is not None
    bank.ingest(NeighborReport("b", 1.0, np.zeros(3), None, 5.0, speed_max_mps=13.0), 1.0)
    ids, est = bank.step(2.0)
    assert est.reach is not None and ids == ["a", "b"]
    assert np.isnan(est.reach.bound_m[0]) and np.isfinite(est.reach.bound_m[1])


def test_a_report_that_outruns_its_speed_bound_drops_the_reachable_ball() -> None:
    """A source that states 5 m/s for an aircraft flying 30 m/s: the second report lies
    outside the reachable ball (beyond its own error), so the bound is wrong for this
    aircraft and its track never uses it again; the kinematic ball carries on."""
    bank = _bank(kind="kalman")
    for k in range(4):
        t = float(k)
        assert bank.ingest(_rep(t, [30.0 * t, 0.0, -50.0], [30.0, 0.0, 0.0], 5.0), t).accepted
        _, est = bank.step(t)
        dropped = est.reach is None or bool(np.isnan(est.reach.bound_m[0]))
        assert dropped == (k >= 1)
    assert bank.too_fast == 1
    assert np.isfinite(est.bound_m[0])


@pytest.mark.parametrize("speed_max", [13.0, 0.0])
def test_a_track_born_without_velocity_starts_inside_its_certificate(
    tmp_path: Path, speed_max: float
) -> None:
    """Issue 36, finding 2 at a track's birth: a UAV on ADS-B, 1 Hz, no velocity in its
    reports, crossing 40 m clear. Its first ball grows at k σ_V of the velocity prior
    (40 m/s): without a speed bound every candidate's h was below zero for the first
    seconds (h −409 m, softened commands, measured); with the flight configuration's
    13 m/s the reachable ball certifies from the first report. Full MAVLink path (lockstep),
    true separation on the simulator's ground truth."""
    sc = parse_scenario({
        "name": "born-blind", "duration_s": 5.0,
        "own": {"start_ned_m": [0, 0, -50], "goal_ned_m": [300, 0, -50]},
        "intruder": [{
            "id": "X", "icao": 0xABC123,
            "motion": {"kind": "crossing", "speed_mps": 10.0, "meet_time_s": 20.0,
                       "own_speed_mps": 8.0, "angle_deg": 90.0, "lateral_offset_m": 40.0},
            "report": {"rate_hz": 1.0, "latency_s": 0.5, "pos_noise_m": 5.0,
                       "velocity_valid": False, "seed": 11},
        }],
    })  # fmt: skip
    traffic = dataclasses.replace(FLIGHT_CFG.traffic, adsb_uav_speed_max_mps=speed_max)
    s = run_lockstep(sc, dataclasses.replace(FLIGHT_CFG, traffic=traffic), tmp_path)
    assert s["violations"] == 0 and s["min_true_separation_m"] >= 40.0
    if speed_max:
        assert s["actions"] == {"pass": s["ticks"]}
    else:
        assert s["actions"].get("softened", 0) > 25


def test_the_learned_residual_predicts_an_orbit_3_s_ahead_better_than_the_imm_alone() -> None:
    """An inspection orbit (80 m at 10 m/s: 1.25 m/s², 7.2°/s, faster than the IMM's turn
    models), position-only reports at 1 Hz with 3 m noise and 20 % dropout, 300 s: the IMM
    with a learned residual acceleration predicts 3 s ahead at most 0.8× the IMM's error
    (issue 35's bar for the network; 0.71× here and 0.58× over `bench structured`'s orbits,
    against 0.47× and 0.49× before the IMM had its constant-acceleration model), and its
    bound still holds the truth at every tick."""
    model = ReportModel(rate_hz=1.0, pos_noise_m=3.0, dropout=0.2, velocity_valid=False, seed=5)
    row = {
        kind: estimation_case(kind, "orbit", model, 1.0, 3.0, 300.0, seed=1, horizon_s=3.0)
        for kind in ("imm", "imm_nn")
    }
    assert row["imm_nn"]["pred_err_m"] <= 0.8 * row["imm"]["pred_err_m"]
    assert row["imm_nn"]["coverage"] == 1.0


@pytest.mark.parametrize("motion", ["straight", "switching", "random_accel"])
def test_the_learned_residual_is_never_worse_than_the_imm_where_there_is_nothing_to_learn(
    motion: str,
) -> None:
    """Motion without a repeating structure, 1 Hz, 3 m noise, 0.9 s latency: the gate keeps
    the learned term to where it predicted better on the track's own reports, so the error
    one report ahead is within 2 % of the IMM's alone."""
    model = ReportModel(rate_hz=1.0, latency_s=0.9, pos_noise_m=3.0, dropout=0.2, seed=7)
    err = {
        kind: estimation_case(kind, motion, model, 1.0, 3.0, 120.0, seed=2)["pred_err_m"]
        for kind in ("imm", "imm_nn")
    }
    assert err["imm_nn"] <= 1.02 * err["imm"]


class _OrbitThenStraight:
    """An orbit about the origin until `t_switch_s`, then straight along its tangent."""

    def __init__(self, t_switch_s: float) -> None:
        self._orbit = im.Turning(np.array([0.0, 0.0, -60.0]), 80.0, 10.0)
        self._straight: im.Straight | None = None
        self._t, self._t_switch = 0.0, t_switch_s
        self.p_ned_m, self.v_ned_mps = self._orbit.p_ned_m, self._orbit.v_ned_mps

    def step(self, dt_s: float) -> None:
        self._t += dt_s
        if self._straight is None and self._t >= self._t_switch:
            self._straight = im.Straight(self.p_ned_m, self.v_ned_mps)
        motion: im.IntruderMotion = self._straight or self._orbit
        motion.step(dt_s)
        self.p_ned_m, self.v_ned_mps = motion.p_ned_m, motion.v_ned_mps


def test_the_learned_residual_keeps_its_ball_when_the_motion_it_learned_stops() -> None:
    """Where the learned term is most wrong: it has learned an orbit and is in use when the
    aircraft straightens out. The ball still holds the truth at every tick (its b̈ counts
    ‖â‖: the error's second derivative is a − â), so does the ball from before each report
    (predicted with the â then in use), and the gate drops the term afterwards."""
    truth = _OrbitThenStraight(200.0)
    gen = ReportGenerator(
        "T", ReportModel(rate_hz=1.0, pos_noise_m=3.0, velocity_valid=False, seed=9), 0
    )
    bank = _bank(kind="imm_nn")
    used_before: list[bool] = []
    used_after: list[bool] = []
    for k in range(3001):
        t = k * 0.1
        for rep in gen.poll(t, truth.p_ned_m, truth.v_ned_mps):
            assert bank.ingest(rep, t).accepted
        ids, est = bank.step(t)
        if not ids:
            truth.step(0.1)
            continue
        err = float(np.linalg.norm(est.p_ned_m[0] - truth.p_ned_m))
        assert err <= est.bound_m[0], (
            f"t = {t:.1f} s: error {err:.2f} m > bound {est.bound_m[0]:.2f} m"
        )
        assert est.bound_accel_mps2[0] == pytest.approx(3.0 + np.linalg.norm(est.a_ned_mps2[0]))
        prev = est.previous
        if prev is not None and np.isfinite(prev.bound_m[0]):  # the ball before the report
            err_prev = float(np.linalg.norm(prev.p_ned_m[0] - truth.p_ned_m))
            assert err_prev <= prev.bound_m[0], f"t = {t:.1f} s: the previous ball misses"
        on = bool(np.any(est.a_ned_mps2[0] != 0.0))
        (used_before if 150.0 < t < 200.0 else used_after if t > 260.0 else []).append(on)
        truth.step(0.1)
    assert np.mean(used_before) > 0.9
    assert not any(used_after)


def test_the_learned_residual_forgets_without_growing_unbounded() -> None:
    """Twenty minutes of straight flight at 1 Hz: forgetting would grow the fit's covariance
    in the directions the reports never excite by e^{Δ/memory} per report (400× here, then
    huge gains at the next manoeuvre and NaN); it stays within the weights' prior, finite."""
    truth = im.Straight(np.array([0.0, 0.0, -60.0]), np.array([12.0, 3.0, 0.0]))
    gen = ReportGenerator("S", ReportModel(rate_hz=1.0, pos_noise_m=3.0, seed=4), 0)
    bank = _bank(kind="imm_nn")
    for k in range(1201):
        for rep in gen.poll(float(k), truth.p_ned_m, truth.v_ned_mps):
            assert bank.ingest(rep, float(k)).accepted
        bank.step(float(k))
        truth.step(1.0)
    est = bank.est
    assert isinstance(est, LearnedResidual)
    P = est.P_rls[bank._tr.ids["S"]]
    assert np.isfinite(P).all()
    assert float(np.linalg.eigvalsh(P)[-1]) <= est.cfg.residual_weight_sd**2 * (1 + 1e-9)
