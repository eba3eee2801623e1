"""Benchmarks that print figures (never timed tests)."""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import itertools
import math
import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import CompanionConfig, EstimatorConfig, FilterConfig
from companion.core import tracks
from companion.core.barrier import NeighborEstimates, barrier_rows
from companion.core.estimators import turn_transition
from companion.core.filter import Action, SafetyFilter
from companion.core.observer import EstimatorBank
from companion.core.qp import make_backend
from companion.core.report import SIGMAS_PER_ACCURACY, NeighborReport
from companion.errors import CompanionError
from companion.logs.record import NeighborRecord, TickRecord
from sim_bridge import intruders as im
from sim_bridge.intruders import IntruderMotion
from sim_bridge.reports import ReportGenerator
from sim_bridge.scenario import IntruderSpec, OwnSpec, ReportModel, Scenario, StraightMotion

Arr = NDArray[np.float64]


def _neighbor_sets(
    n: int, ticks: int, rng: np.random.Generator, kind: str, own_ned_m: Arr
) -> list[NeighborEstimates]:
    """Neighbors 150-1500 m from `own_ned_m`; for `kind` "qp" one closes head-on near its
    braking distance (the QP runs every tick), for "pass" all are 400-1500 m away (the
    nominal is safe: the pass-through tick, the common case in flight)."""
    sets = []
    for _ in range(ticks):
        r = rng.uniform(150.0 if kind == "qp" else 400.0, 1500.0, n)
        th = rng.uniform(0, 2 * np.pi, n)
        p = np.stack([r * np.cos(th), r * np.sin(th), rng.uniform(-5, 5, n)], axis=1)
        v = np.concatenate([rng.uniform(-10, 10, (n, 2)), np.zeros((n, 1))], axis=1)
        if kind == "qp":
            p[0] = [rng.uniform(95.0, 105.0), rng.uniform(-3, 3), 0.0]
            v[0] = [-10.0, 0.0, 0.0]
        b = rng.uniform(0.0, 5.0, n)
        sets.append(
            NeighborEstimates.constant_velocity(p + own_ned_m, v, b, np.full(n, 0.5), np.zeros(n))
        )
    return sets


def _pct(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples), q)) if samples else float("nan")


def bench_tick(
    base: FilterConfig | None = None,
    ns: Sequence[int] = (1, 2, 10, 50, 200),
    ticks: int = 2000,
    backends: Sequence[str] = ("piqp", "daqp"),
    seed: int = 7,
) -> list[dict[str, Any]]:
    """Per-tick cost of `SafetyFilter.step` (row assembly, pass-through check, QP,
    verification) with filter configuration `base` (built in: `FilterConfig()`) and each
    backend, beside the bare solve of the same problem, timed tick by tick in one run; and
    the pass-through tick (`kind` "pass", no QP: the backend does not matter). The bare
    solve's problem has the neighbors' rows (each neighbor's largest-h candidate), not the
    floor's or the lag interval's part rows. Each neighbor is one ball (no ball before its
    last report, no reachable ball): with the flight configuration's half-planes, 18
    candidates a neighbor, not a track's 54."""
    rows_out: list[dict[str, Any]] = []
    p = np.array([0.0, 0.0, -50.0])  # 50 m up: above the flight configuration's 10 m floor
    v = np.array([8.0, 0.0, 0.0])
    u_nom = np.array([10.0, 0.0, 0.0])
    cases = [(b, "qp") for b in backends] + [(backends[0], "pass")]
    for backend, kind in cases:
        start = base or FilterConfig()
        cfg = dataclasses.replace(start, qp=dataclasses.replace(start.qp, backend=backend))  # type: ignore[arg-type]
        for n in ns:
            rng = np.random.default_rng(seed + n)
            sets = _neighbor_sets(n, ticks, rng, kind, p)
            filt = SafetyFilter(cfg)
            bare = make_backend(backend, cfg.qp.max_iter)
            tick_us: list[float] = []
            qp_us: list[float] = []
            qp_ran = 0
            softened = 0
            for est in sets[:20]:  # warm-up
                filt.step(p, v, u_nom, est)
            for est in sets:
                t0 = time.perf_counter_ns()
                res = filt.step(p, v, u_nom, est)
                tick_us.append((time.perf_counter_ns() - t0) / 1e3)
                if res.action is Action.PASS:
                    continue
                qp_ran += 1
                softened += res.action is not Action.FILTER
                rows = barrier_rows(p, v, est, cfg.barrier, cfg.vehicle)
                target = u_nom if res.u_target_ned_mps is None else res.u_target_ned_mps
                live = np.any(rows.coef != 0.0, axis=1) | (rows.rhs > 0.0)
                problem = filt.main_problem(p, v, target, rows.coef[live], rows.rhs[live], None)
                t1 = time.perf_counter_ns()
                bare.solve(problem)
                qp_us.append((time.perf_counter_ns() - t1) / 1e3)
            row: dict[str, Any] = {
                "backend": backend if kind == "qp" else "-",
                "kind": kind,
                "n": n,
                "ticks": ticks,
                "qp_share": qp_ran / ticks,
                "softened": softened,
                "tick_p50_us": _pct(tick_us, 50),
                "tick_p99_us": _pct(tick_us, 99),
                "qp_p50_us": _pct(qp_us, 50),
                "qp_p99_us": _pct(qp_us, 99),
            }
            row["overhead_ratio_p50"] = row["tick_p50_us"] / row["qp_p50_us"]
            rows_out.append(row)
    return rows_out


def _straight_intruder(
    ident: str, p0_ned_m: Arr, v_ned_mps: Arr, report: ReportModel, icao: int, callsign: str = ""
) -> IntruderSpec:
    """A level straight-line ADS-B intruder of a benchmark scenario."""
    return IntruderSpec(
        id=ident,
        motion_kind="straight",
        motion=StraightMotion(
            (float(p0_ned_m[0]), float(p0_ned_m[1]), float(p0_ned_m[2])),
            (float(v_ned_mps[0]), float(v_ned_mps[1]), 0.0),
        ),
        report=report,
        icao=icao,
        callsign=callsign,
    )


def _traffic_scenario(n_intruders: int) -> Scenario:
    """Own vehicle 300 m north at 8 m/s; `n_intruders` straight ADS-B intruders (10 m/s,
    1 Hz, 0.5 s late, 3 m noise) crossing its path at spread times and angles."""
    intruders = []
    for i in range(n_intruders):
        t_meet = 12.0 + 20.0 * i / max(n_intruders, 1)
        meet = np.array([8.0 * t_meet, 15.0 * ((i % 3) - 1), -50.0])
        ang = math.radians(60.0 + 240.0 * i / max(n_intruders, 1))
        v = 10.0 * np.array([math.cos(ang), math.sin(ang), 0.0])
        p0 = meet - v * t_meet
        report = ReportModel(rate_hz=1.0, latency_s=0.5, pos_noise_m=3.0, vel_noise_mps=0.5, seed=i)
        intruders.append(_straight_intruder(f"T{i:02d}", p0, v, report, 0xC30000 + i))
    own = OwnSpec((0.0, 0.0, -50.0), (300.0, 0.0, -50.0))
    return Scenario(f"traffic{n_intruders}", 60.0, 0.02, own, tuple(intruders))


def bench_lockstep(
    cfg: CompanionConfig,
    intruders: Sequence[int] = (1, 10),
    top: int = 12,
    duration_s: float = 60.0,
) -> dict[str, Any]:
    """Sim-seconds per wall-second of lockstep flight (MAVLink bytes both ways, decoder,
    tick, encoder; no logs, as in a campaign), then a cProfile run of the same flight for
    where the time goes (its own, slower, wall time)."""
    import cProfile
    import pstats
    import tempfile
    from pathlib import Path

    from .sitl import Lockstep

    rows: list[dict[str, Any]] = []
    profiles: dict[str, list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        # First-call costs (solver set-up, lazy imports) stay out of the figures.
        Lockstep(_traffic_scenario(1), cfg, Path(tmp), record=False).run(2.0)
        for n in intruders:
            sc = dataclasses.replace(_traffic_scenario(n), duration_s=duration_s)
            steps = math.ceil(sc.duration_s / sc.dt_s)
            t0 = time.perf_counter()
            Lockstep(sc, cfg, Path(tmp), record=False).run()
            wall = time.perf_counter() - t0
            rows.append(
                {
                    "scenario": sc.name,
                    "intruders": n,
                    "sim_s": sc.duration_s,
                    "wall_s": wall,
                    "sim_per_wall": sc.duration_s / wall,
                    "step_us": wall / steps * 1e6,
                }
            )
            ls = Lockstep(sc, cfg, Path(tmp), record=False)
            prof = cProfile.Profile()
            prof.enable()
            ls.run()
            prof.disable()
            stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
            total = sum(v[2] for v in stats.values())
            ranked = sorted(stats.items(), key=lambda kv: kv[1][2], reverse=True)[:top]
            profiles[sc.name] = [
                {
                    "function": f"{Path(f).name}:{line}({name})",
                    "calls": v[1],
                    "own_share": v[2] / total,
                    "cum_share": v[3] / total,
                }
                for (f, line, name), v in ranked
            ]
    return {"rows": rows, "profiles": profiles}


def _parser(mav: Any) -> Any:
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    return parser


def bench_codec(repeats: int = 20_000) -> list[dict[str, Any]]:
    """Decoding one datagram of each hot message (the vehicle's and its traffic's), and
    encoding the setpoint: pymavlink's own parser (`parse_buffer`, CRC checked) and `pack`
    beside ours (`link.fastcodec`), in one process, alternating, best of five batches each.
    Not `link.codec.parse_frames`: it hands such datagrams to `fastcodec` itself."""
    from pymavlink.dialects.v20 import common as mav

    from companion.link.fastcodec import SETPOINT, decode_datagram, encode

    ap = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    samples = {
        "HEARTBEAT": ap.heartbeat_encode(2, 12, 0x9D, 0x40000, 4),
        "LOCAL_POSITION_NED": ap.local_position_ned_encode(1234, 1.0, 2.0, -50.0, 0.1, 0.2, 0.3),
        "GLOBAL_POSITION_INT": ap.global_position_int_encode(
            1234, 473977420, 85455940, 538000, 50000, 100, -20, 3, 9000
        ),
        "ADSB_VEHICLE": ap.adsb_vehicle_encode(
            0xABCDEF, 473987420, 85455940, 1, 538000, 9000, 1000, 0, b"TEST1234\0", 14, 1,
            0x1F, 1200,
        ),
    }  # fmt: skip
    values = (1234, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x0DC7, 0.0, 0.0, 0.0, 1.5, -2.0, 0.25,
              0.0, 0.0, 0.0, 0.0, 0.0)  # fmt: skip
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=191)
    jobs: list[tuple[str, Callable[[], object], Callable[[], object], int]] = [
        (
            name,
            functools.partial(_parser(mav).parse_buffer, data),
            functools.partial(decode_datagram, data),
            len(data),
        )
        for name, data in ((n, bytes(m.pack(ap))) for n, m in samples.items())
    ]
    jobs.append(
        (
            "SET_POSITION_TARGET_LOCAL_NED (encode)",
            lambda: enc.set_position_target_local_ned_encode(*values).pack(enc),
            functools.partial(encode, SETPOINT, values, 1, 191, 0),
            len(encode(SETPOINT, values, 1, 191, 0)),
        )
    )
    rows = []
    for name, ours_ref, ours, size in jobs:
        cases = {"pymavlink": ours_ref, "fastcodec": ours}
        best = {k: math.inf for k in cases}
        for _ in range(5):
            for label, f in cases.items():
                t0 = time.perf_counter()
                for _ in range(repeats // 5):
                    f()
                best[label] = min(best[label], (time.perf_counter() - t0) / (repeats // 5))
        rows.append(
            {
                "message": name,
                "bytes": size,
                "pymavlink_us": best["pymavlink"] * 1e6,
                "fastcodec_us": best["fastcodec"] * 1e6,
                "speedup": best["pymavlink"] / best["fastcodec"],
            }
        )
    return rows


def format_table(rows: list[dict[str, Any]], columns: Sequence[str]) -> str:
    """Fixed-width text table of `rows` restricted to `columns`."""

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
        return str(v)

    body = [[cell(r.get(c, "")) for c in columns] for r in rows]
    widths = [max([len(c), *(len(b[i]) for b in body)]) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True))]
    lines += ["  ".join(x.rjust(w) for x, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


Row = dict[str, Any]  # one estimation case's figures

FILTERPY_IMM = "filterpy_imm"  # the library baseline's name in the rows
# The CV Kalman filter with its process noise tuned in hindsight on each motion: of
# HINDSIGHT_PSDS, the PSD whose mean one-report-ahead error over that motion's cases is least.
KALMAN_HINDSIGHT = "kalman_hindsight"
HINDSIGHT_PSDS = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
ESTIMATION_MOTIONS = ("straight", "turning", "figure_eight", "random_accel", "switching")
ESTIMATORS = ("nn", "kalman", "imm", "imm_nn", FILTERPY_IMM, KALMAN_HINDSIGHT)
# ADS-B dating as the decoder does it: whole-second tslc, the hidden second's middle.
_HIDDEN_S = 1.0


def _bench_motion(kind: str, seed: int) -> IntruderMotion:
    if kind == "straight":
        return im.Straight(np.array([0.0, 0.0, -100.0]), np.array([20.0, 5.0, 0.0]))
    if kind == "turning":
        return im.Turning(np.array([0.0, 0.0, -100.0]), 300.0, 20.0, phase_deg=float(seed * 37))
    if kind == "figure_eight":  # the paper's kind of motion: 15 m/s, up to 1.5 m/s²
        return im.Lissajous(
            np.array([0.0, 0.0, -100.0]),
            np.array([300.0, 150.0, 0.0]),
            np.array([0.05, 0.1, 0.0]),
            np.array([0.0, float(seed), 0.0]),
        )
    if kind == "orbit":  # an inspection orbit: 80 m about a point at 10 m/s (1.25 m/s², 7.2°/s)
        return im.Turning(np.array([0.0, 0.0, -60.0]), 80.0, 10.0, phase_deg=float(seed * 37))
    if kind == "survey":  # a lawn-mower survey, 300 m legs 40 m apart at 12 m/s, flown again
        legs = [(0.0, 0.0), (300.0, 0.0), (300.0, 40.0), (0.0, 40.0), (0.0, 80.0), (300.0, 80.0)]
        out = [(n, e + 10.0 * seed, -60.0) for n, e in legs]
        return im.Waypoints(np.array(out + out[-2:0:-1]), 12.0, accel_max_mps2=2.0, loop=True)
    if kind == "switching":  # straight, a 90° turn at 2 m/s², straight
        pts = np.array([[0.0, 0.0, -100.0], [1200.0, 0.0, -100.0], [1200.0, 1200.0, -100.0]])
        return im.Waypoints(pts, 20.0, accel_max_mps2=2.0, loop=False)
    return im.RandomAccel(
        np.array([0.0, 0.0, -100.0]), np.array([15.0, 0.0, 0.0]), 1.5, 3.0, 30.0, seed
    )


class _BankTracker:
    """The companion's own estimator bank (any `estimator.kind`) on one intruder."""

    def __init__(self, cfg: EstimatorConfig, eps_v: float, a_max: float) -> None:
        self.bank = EstimatorBank(cfg, eps_v, a_max)

    def ingest(self, rep: NeighborReport, t_s: float) -> bool:
        return self.bank.ingest(rep, t_s).accepted

    def estimate(self, t_s: float) -> tuple[Arr, float] | None:
        ids, est = self.bank.step(t_s)
        return (est.p_ned_m[0], float(est.bound_m[0])) if ids else None

    def predict(self, t_s: float) -> Arr | None:
        return self.bank.predict_position("X", t_s)


class _ImmTracker:
    """filterpy's IMM: constant velocity + coordinated turns at ±4°/s (fixed rates, so
    every model is linear), the strongest maintained baseline that fits. Measurement noise
    is the report's true R; Q is white-noise acceleration of PSD `q` per model. It reports
    no error bound: coverage and bound columns are NaN for it."""

    _OMEGA = math.radians(4.0)

    def __init__(self, q_cv: float = 1.0, q_ct: float = 0.3) -> None:
        try:
            from filterpy.common import Q_discrete_white_noise
            from filterpy.kalman import IMMEstimator, KalmanFilter
        except ImportError as exc:
            raise CompanionError(
                "the IMM baseline needs filterpy: pip install 'drone-safety-companion[bench]'"
            ) from exc

        self._white_noise = Q_discrete_white_noise
        self._kf = KalmanFilter
        self._imm_cls = IMMEstimator
        self._q = (q_cv, q_ct, q_ct)
        self._omegas = (0.0, self._OMEGA, -self._OMEGA)
        self.imm: Any = None
        self.t_last = 0.0
        self.origin = np.zeros(3)

    def ingest(self, rep: NeighborReport, t_s: float) -> bool:
        sigma = (rep.accuracy_m or 1.0) / SIGMAS_PER_ACCURACY
        z = rep.p_ned_m - self.origin
        H = np.hstack([np.eye(3), np.zeros((3, 3))])
        R = np.eye(3) * sigma**2
        if rep.v_ned_mps is not None:
            sv = (rep.velocity_accuracy_mps or 1.0) / SIGMAS_PER_ACCURACY
            z = np.concatenate([z, rep.v_ned_mps])
            H, R = np.eye(6), np.diag([sigma**2] * 3 + [sv**2] * 3)
        if self.imm is None:
            self.origin = rep.p_ned_m.copy()
            filters = []
            for _ in self._omegas:
                kf = self._kf(dim_x=6, dim_z=3)
                kf.x = np.zeros(6)
                if rep.v_ned_mps is not None:
                    kf.x[3:] = rep.v_ned_mps
                v_sd = 10.0 if rep.v_ned_mps is None else R[3, 3] ** 0.5
                kf.P = np.diag([sigma**2] * 3 + [v_sd**2] * 3)
                filters.append(kf)
            trans = np.full((3, 3), 0.025) + np.eye(3) * (0.95 - 0.025)
            self.imm = self._imm_cls(filters, np.array([0.8, 0.1, 0.1]), trans)
            self.t_last = rep.t_s
            return True
        dt = rep.t_s - self.t_last
        if dt <= 0.0:
            return False
        for kf, w, q in zip(self.imm.filters, self._omegas, self._q, strict=True):
            kf.F = turn_transition(w, dt)
            kf.Q = self._white_noise(dim=2, dt=dt, var=q, block_size=3, order_by_dim=False)
            kf.H, kf.R, kf.dim_z = H, R, H.shape[0]
        self.imm.predict()
        self.imm.update(z)
        self.t_last = rep.t_s
        return True

    def predict(self, t_s: float) -> Arr | None:
        if self.imm is None:
            return None
        dt = max(t_s - self.t_last, 0.0)
        out = sum(
            mu * (turn_transition(w, dt) @ kf.x)[:3]
            for mu, kf, w in zip(self.imm.mu, self.imm.filters, self._omegas, strict=True)
        )
        return np.asarray(out) + self.origin

    def estimate(self, t_s: float) -> tuple[Arr, float] | None:
        p = self.predict(t_s)
        return None if p is None else (p, math.nan)


def estimation_case(
    estimator: EstimatorConfig | str,
    motion: str,
    report: ReportModel,
    velocity_error_mps: float,
    neighbor_accel_max_mps2: float,
    duration_s: float = 120.0,
    dt_s: float = 0.1,
    seed: int = 0,
    horizon_s: float | None = None,
) -> dict[str, Any]:
    """One intruder, one report model: error, prediction error, bound coverage.

    `estimator` is a bank configuration, a bank kind, or FILTERPY_IMM (the library
    baseline). The prediction is `horizon_s` ahead of each used report (None: one report
    interval). Reports are dated as the ADS-B decoder dates them: whole-second `tslc`, the
    hidden second's middle, so the report model's latency is partly hidden, as in flight."""
    truth = _bench_motion(motion, seed)
    gen = ReportGenerator("X", report, seed)
    tracker: _BankTracker | _ImmTracker
    if estimator == FILTERPY_IMM:
        tracker, name = _ImmTracker(), FILTERPY_IMM
        baseline = "filterpy IMM: CV + CT ±4°/s, true R"
    else:
        cfg = (
            estimator if isinstance(estimator, EstimatorConfig) else EstimatorConfig(kind=estimator)  # type: ignore[arg-type]
        )
        tracker = _BankTracker(cfg, velocity_error_mps, neighbor_accel_max_mps2)
        name = cfg.kind
        baseline = {
            "nn": "the paper's observer (on the CV Kalman gain)",
            "kalman": f"CV Kalman, true R, q = {cfg.kalman_accel_psd:g} (ours)",
            "imm": f"IMM in the bank: CV + CT ±{cfg.imm_turn_rate_dps:g}°/s + horizontal CA, "
            "true R, CV between reports (ours)",
            "imm_nn": "the bank's IMM with a learned residual acceleration (ours)",
        }.get(name, name)
    steps = round(duration_s / dt_s) + 1
    p_true = np.zeros((steps, 3))
    errs: list[float] = []
    covered: list[bool] = []
    bounds: list[float] = []
    predictions: list[tuple[int, Arr]] = []
    horizon = round((horizon_s or 1.0 / report.rate_hz) / dt_s)
    for k in range(steps):
        t = k * dt_s
        p_true[k] = truth.p_ned_m
        for rep in gen.poll(t, truth.p_ned_m, truth.v_ned_mps):
            tslc = math.floor(t - rep.t_s + 1e-9)
            half = 0.5 * _HIDDEN_S
            dated = dataclasses.replace(rep, t_s=t - tslc - half, time_uncertainty_s=half)
            if tracker.ingest(dated, t):
                k_meas = round(rep.t_s / dt_s)
                pred = tracker.predict(dated.t_s + horizon * dt_s)
                if pred is not None:
                    predictions.append((k_meas + horizon, pred))
        est = tracker.estimate(t)
        if est is not None:
            err = float(np.linalg.norm(est[0] - truth.p_ned_m))
            errs.append(err)
            bounds.append(est[1])
            covered.append(err <= est[1])
        truth.step(dt_s)
    pred_err = [float(np.linalg.norm(p - p_true[k])) for k, p in predictions if k < steps]
    e = np.asarray(errs)
    has_bound = name != FILTERPY_IMM and bool(bounds)
    return {
        "estimator": name,
        "motion": motion,
        "rate_hz": report.rate_hz,
        "horizon_s": horizon * dt_s,
        "latency_s": report.latency_s,
        "noise_m": report.pos_noise_m,
        "bias_m": report.bias_m,
        "velocity_valid": report.velocity_valid,
        "dropout": report.dropout,
        "rmse_m": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
        "pred_err_m": float(np.mean(pred_err)) if pred_err else float("nan"),
        "coverage": float(np.mean(covered)) if has_bound else float("nan"),
        "bound_mean_m": float(np.mean(bounds)) if has_bound else float("nan"),
        # mean bound over the p99 true error: 1 would be a bound exactly as wide as needed
        "tightness": float(np.mean(bounds) / np.percentile(e, 99)) if has_bound else float("nan"),
        "baseline": baseline,
    }


def estimation_grid(
    rates: Sequence[float] = (1.0, 5.0),
    latencies: Sequence[float] = (0.0, 0.9),
    noises: Sequence[float] = (0.0, 3.0),
    velocity: Sequence[bool] = (False, True),
    motions: Sequence[str] = ESTIMATION_MOTIONS,
    dropout: float = 0.2,
    bias_m: float = 0.0,
) -> list[tuple[str, ReportModel, int]]:
    """The seeded set of (motion, report model, seed) cases; `bias_m` adds a GNSS-like
    slowly varying error (σ per axis, 60 s correlation) to every noisy case."""
    cases = []
    for i, (motion, rate, lat, noise, vel) in enumerate(
        itertools.product(motions, rates, latencies, noises, velocity)
    ):
        model = ReportModel(
            rate_hz=rate,
            latency_s=lat,
            pos_noise_m=noise,
            vel_noise_mps=noise / 6.0,
            dropout=dropout,
            velocity_valid=vel,
            bias_m=bias_m if noise else 0.0,
            seed=100 + i,
        )
        cases.append((motion, model, i))
    return cases


def bench_estimation(
    estimators: Sequence[str] = ESTIMATORS,
    velocity_error_mps: float = 1.0,
    neighbor_accel_max_mps2: float = 3.0,
    duration_s: float = 120.0,
    cases: Sequence[tuple[str, ReportModel, int]] | None = None,
    bias_share: float | None = None,
    base: EstimatorConfig | None = None,
) -> list[dict[str, Any]]:
    """The bank's estimators (NN observer, Kalman filter, IMM), filterpy's IMM and the CV
    Kalman filter tuned in hindsight (KALMAN_HINDSIGHT) side by side on the same cases. The
    bank's settings are `base` (default: the built-in ones) with each row's kind and, if
    given, `bias_share`."""
    bank = base or EstimatorConfig()
    if bias_share is not None:
        bank = dataclasses.replace(bank, bias_share=bias_share)

    def run(est: EstimatorConfig | str, motion: str, model: ReportModel, seed: int) -> Row:
        return estimation_case(
            est, motion, model, velocity_error_mps, neighbor_accel_max_mps2, duration_s, seed=seed
        )

    rows = []
    grid = list(cases if cases is not None else estimation_grid())
    if KALMAN_HINDSIGHT in estimators:
        rows += _hindsight_rows(grid, bank, run)
    for motion, model, seed in grid:
        for kind in (k for k in estimators if k != KALMAN_HINDSIGHT):
            est: EstimatorConfig | str = (
                kind if kind == FILTERPY_IMM else dataclasses.replace(bank, kind=kind)  # type: ignore[arg-type]
            )
            rows.append(run(est, motion, model, seed))
    return rows


def _hindsight_rows(
    grid: Sequence[tuple[str, ReportModel, int]],
    bank: EstimatorConfig,
    run: Callable[[EstimatorConfig, str, ReportModel, int], Row],
) -> list[Row]:
    """Per motion, the CV Kalman filter's rows at the PSD of HINDSIGHT_PSDS with the least
    mean one-report-ahead error over that motion's cases: the yardstick a tuner with the
    truth in hand would pick (no flight filter can, it must serve every motion)."""
    out = []
    for motion in dict.fromkeys(m for m, _, _ in grid):
        mine = [(model, seed) for m, model, seed in grid if m == motion]
        tried = []
        for q in HINDSIGHT_PSDS:
            cfg = dataclasses.replace(bank, kind="kalman", kalman_accel_psd=q)
            rs = [run(cfg, motion, model, seed) for model, seed in mine]
            tried.append((float(np.mean([r["pred_err_m"] for r in rs])), q, rs))
        _, q_best, best = min(tried, key=lambda x: x[0])
        for r in best:
            r["estimator"] = KALMAN_HINDSIGHT
            r["baseline"] = f"CV Kalman, true R, q = {q_best:g} tuned in hindsight on {motion}"
        out += best
    return out


STRUCTURED_MOTIONS = ("orbit", "figure_eight", "survey")
STRUCTURED_ESTIMATORS = ("kalman", "imm", "imm_nn", "nn", FILTERPY_IMM, KALMAN_HINDSIGHT)
# The yardstick of a learned estimator: the best of these (the bank's IMM, filterpy's IMM
# extrapolating with its models' mixture, the CV Kalman filter tuned in hindsight).
MODEL_BASED = (KALMAN_HINDSIGHT, "imm", FILTERPY_IMM)


def _at_horizon(
    run: Callable[[EstimatorConfig | str, int, str, ReportModel, float], Row],
    h: float,
    cfg: EstimatorConfig,
    motion: str,
    model: ReportModel,
    seed: int,
) -> Row:
    """`run` at horizon h, called as `_hindsight_rows` calls its cases."""
    return run(cfg, seed, motion, model, h)


def bench_structured(
    estimators: Sequence[str] = STRUCTURED_ESTIMATORS,
    horizons_s: Sequence[float] = (1.0, 2.0, 3.0),
    duration_s: float = 300.0,
    base: EstimatorConfig | None = None,
) -> list[Row]:
    """Repeating motion, where a learned estimator should earn its place: an inspection
    orbit, a figure-eight and a lawn-mower survey flown again, 1 Hz reports with 20 % and
    50 % dropout, with and without noise and velocity, predicted 1-3 s ahead of each used
    report. Each row is one case, one estimator, one horizon; KALMAN_HINDSIGHT's are the CV
    Kalman filter's tuned in hindsight on that motion and horizon (`_hindsight_rows`)."""
    bank = base or EstimatorConfig()
    cases = [
        (i, motion, ReportModel(
            rate_hz=1.0, latency_s=0.0, pos_noise_m=noise, vel_noise_mps=noise / 6.0,
            dropout=dropout, velocity_valid=vel, seed=300 + i,
        ))
        for i, (motion, dropout, noise, vel) in enumerate(
            itertools.product(STRUCTURED_MOTIONS, (0.2, 0.5), (0.0, 3.0), (False, True))
        )
    ]  # fmt: skip

    def run(est: EstimatorConfig | str, i: int, motion: str, model: ReportModel, h: float) -> Row:
        return estimation_case(est, motion, model, 1.0, 3.0, duration_s, seed=i, horizon_s=h)

    rows = []
    for i, motion, model in cases:
        for kind, h in itertools.product(estimators, horizons_s):
            if kind == KALMAN_HINDSIGHT:
                continue
            est = kind if kind == FILTERPY_IMM else dataclasses.replace(bank, kind=kind)  # type: ignore[arg-type]
            rows.append(run(est, i, motion, model, h))
    if KALMAN_HINDSIGHT in estimators:
        grid = [(motion, model, i) for i, motion, model in cases]
        for h in horizons_s:
            rows += _hindsight_rows(grid, bank, functools.partial(_at_horizon, run, h))
    return rows


def summarise_structured(rows: list[Row]) -> list[Row]:
    """Per (motion, horizon, estimator): mean prediction error over the cases, its ratio to
    the best model-based one (MODEL_BASED) there, and the worst bound coverage."""
    groups: dict[tuple[str, float, str], list[Row]] = {}
    for r in rows:
        groups.setdefault((r["motion"], r["horizon_s"], r["estimator"]), []).append(r)
    mean = {k: float(np.mean([r["pred_err_m"] for r in rs])) for k, rs in groups.items()}
    out = []
    for (motion, h, est), rs in sorted(groups.items()):
        best = min(
            (mean[(motion, h, k)] for k in MODEL_BASED if (motion, h, k) in mean), default=math.nan
        )
        out.append(
            {
                "motion": motion,
                "horizon_s": h,
                "estimator": est,
                "cases": len(rs),
                "pred_err_m": mean[(motion, h, est)],
                "vs_model_based": mean[(motion, h, est)] / best,
                "coverage": float(np.min([r["coverage"] for r in rs])),
            }
        )
    return out


def summarise_estimation(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (estimator, motion, rate): means over the latency/noise/dropout cases."""
    groups: dict[tuple[str, str, float], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["estimator"], r["motion"], r["rate_hz"]), []).append(r)
    out = []
    for (est, motion, rate), rs in sorted(
        groups.items(), key=lambda kv: (kv[0][1], kv[0][2], kv[0][0])
    ):
        out.append(
            {
                "motion": motion,
                "rate_hz": rate,
                "estimator": est,
                "cases": len(rs),
                "rmse_m": float(np.mean([r["rmse_m"] for r in rs])),
                "pred_err_m": float(np.mean([r["pred_err_m"] for r in rs])),
                "coverage": float(np.min([r["coverage"] for r in rs])),
                "bound_mean_m": float(np.mean([r["bound_mean_m"] for r in rs])),
                "tightness": float(np.mean([r["tightness"] for r in rs])),
            }
        )
    return out


def _flood_scenario(n_intruders: int, rate_hz: float) -> str:
    parts = [
        'name = "flood"\nduration_s = 3600.0\n[own]\nstart_ned_m = [0.0, 0.0, -50.0]\n'
        "goal_ned_m = [5000.0, 0.0, -50.0]\n"
    ]
    for i in range(n_intruders):
        a = 2 * np.pi * i / n_intruders
        n, e = 600 * np.cos(a), 600 * np.sin(a)
        parts.append(
            f'[[intruder]]\nid = "F{i}"\nicao = {0xE00000 + i}\n'
            f'[intruder.motion]\nkind = "turning"\ncenter_ned_m = [{n:.1f}, {e:.1f}, -60.0]\n'
            f"radius_m = 200.0\nspeed_mps = 15.0\n"
            f"[intruder.report]\nrate_hz = {rate_hz}\npos_noise_m = 2.0\nseed = {i}\n"
        )
    return "\n".join(parts)


async def _bare_loop(duration_s: float, tick_hz: float) -> list[float]:
    loop = asyncio.get_running_loop()
    period = 1.0 / tick_hz
    start = loop.time()
    late: list[float] = []
    for k in range(1, round(duration_s * tick_hz)):
        delay = start + k * period - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        late.append((loop.time() - start - k * period) * 1e3)
    return late


def bench_loop(
    duration_s: float = 20.0,
    n_intruders: int = 20,
    report_hz: float = 45.0,
    estimator: EstimatorConfig | None = None,
) -> list[dict[str, Any]]:
    """The daemon at 50 Hz against sim_bridge (another process) flooding ~1000 msg/s, with
    the `estimator` settings given (default: the built-in ones)."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from companion.config import DaemonConfig, LinkConfig, LiveViewConfig, TrafficConfig
    from companion.daemon import Daemon
    from companion.logs.flightlog import read_ticks

    from .sitl import free_udp_port

    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        (tmp_path / "flood.toml").write_text(_flood_scenario(n_intruders, report_hz))
        vport, cport = free_udp_port(), free_udp_port()
        sim = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "sim_bridge",
                "--scenario",
                str(tmp_path / "flood.toml"),
                "--bind",
                f"127.0.0.1:{vport}",
                "--target",
                f"127.0.0.1:{cport}",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        cfg = CompanionConfig(
            link=LinkConfig(vehicle=f"udpin:127.0.0.1:{cport}"),
            traffic=TrafficConfig(max_range_m=50_000.0),
            daemon=DaemonConfig(
                tick_hz=50.0, destination_ned_m=(5000.0, 0.0, -50.0), log_dir=str(tmp_path)
            ),
            estimator=EstimatorConfig() if estimator is None else estimator,
        )

        live_cfg = dataclasses.replace(
            cfg, liveview=LiveViewConfig(enabled=True, port=0, rate_hz=10.0)
        )

        async def fly(c: CompanionConfig) -> tuple[Daemon, float, list[TickRecord]]:
            async with Daemon(c, tmp_path) as d:
                t0 = time.monotonic()
                await asyncio.sleep(duration_s)
                elapsed = time.monotonic() - t0
            return d, elapsed, read_ticks(d.log.mcap_path) if d.log else []

        async def measure() -> tuple[list[float], list[tuple[str, Daemon, float, Any]]]:
            bare = await _bare_loop(duration_s / 2, 50.0)  # same process, same flood, no work
            runs = []
            for name, c in (("daemon", cfg), ("daemon + live view (10 Hz)", live_cfg)):
                runs.append((name, *await fly(c)))
                await asyncio.sleep(0.2)  # the closed socket's port is free again
            return bare, runs

        try:
            time.sleep(0.5)
            bare, runs = asyncio.run(measure())
        finally:
            sim.terminate()
            sim.wait(10)
    rows: list[dict[str, Any]] = [
        {
            "case": "bare asyncio loop",
            "tick_hz": 50.0,
            "ticks": len(bare),
            "msgs_per_s": float("nan"),
            "tick_compute_p50_us": 0.0,
            "tick_compute_p99_us": 0.0,
            "jitter_p50_ms": _pct(bare, 50),
            "jitter_p99_ms": _pct(bare, 99),
            "overruns": 0,
            "tracks": 0,
        }
    ]
    for name, daemon, elapsed, ticks in runs:
        compute = [r["compute_us"] for r in ticks]
        jitter = [r["jitter_ms"] for r in ticks]
        rows.append(
            {
                "case": name,
                "tick_hz": 50.0,
                "ticks": len(ticks),
                "msgs_per_s": sum(daemon.core.decoder.received.values()) / elapsed,
                "tick_compute_p50_us": _pct(compute, 50),
                "tick_compute_p99_us": _pct(compute, 99),
                "jitter_p50_ms": _pct(jitter, 50),
                "jitter_p99_ms": _pct(jitter, 99),
                "overruns": daemon.overruns,
                "tracks": daemon.core.bank.n_tracks(),
                "commanding_share": sum(r["commanding"] for r in ticks) / max(len(ticks), 1),
                # From the daemon's start to its first setpoint (vehicle state and origin
                # received, first tick commanding).
                "first_setpoint_s": next((r["t_s"] for r in ticks if r["commanding"]), math.nan),
            }
        )
    return rows


_IMPORT_PROBE = """
import sys, time
t0 = time.perf_counter()
import companion.cli, companion.daemon, companion.runtime
companion.cli.build_parser()  # what `companion run` does first: the subcommands register
dt = time.perf_counter() - t0
plots = sorted({m.split(".")[0] for m in sys.modules} & {"matplotlib", "PIL", "ray", "tqdm"})
print(dt, ",".join(plots))
"""


def bench_startup() -> dict[str, Any]:
    """Import time of what `companion run` loads, in a fresh interpreter, and which
    plotting or analysis packages it pulled in (there should be none)."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _IMPORT_PROBE], capture_output=True, text=True, check=True
    ).stdout.split()
    return {"run_import_s": float(out[0]), "plotting_imported": out[1] if len(out) > 1 else ""}


def bench_analyze(
    minutes: float = 60.0, n_neighbors: int = 20, tick_hz: float = 50.0
) -> dict[str, Any]:
    """Write a synthetic companion log (`minutes` at `tick_hz`, `n_neighbors` tracks) and time
    `companion analyze` on it: wall time and peak memory of the analysis alone."""
    import math
    import resource
    import tempfile
    from pathlib import Path

    from companion.logs.flightlog import FlightLog

    from .flightdata import read
    from .report import analyse

    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "long.mcap"
        log = FlightLog(path)
        log.meta(0, {"config": {"barrier": {"r_h_m": 10.0, "r_v_m": 10.0}}})
        n_ticks = round(minutes * 60 * tick_hz)
        t0 = time.perf_counter()
        for k in range(n_ticks):
            t = k / tick_hz
            nbs: list[NeighborRecord] = [
                {
                    "id": tracks.adsb(i),
                    "source": "adsb",
                    "heard_as": [tracks.adsb(i)],
                    "uas_id": "",
                    "p_est_ned_m": [500 * math.cos(t / 60 + i), 500 * math.sin(t / 60 + i), -50.0],
                    "v_est_ned_mps": [1.0, 2.0, 0.0],
                    "bound_m": 12.0,
                    "bound_vertical_m": 0.0,
                    "h": 400.0 + i,
                    "active": False,
                }
                for i in range(n_neighbors)
            ]
            log.tick(
                int(t * 1e9),
                {
                    "t_s": t,
                    "own_p_ned_m": [t, 0.0, -50.0],
                    "own_v_ned_mps": [1.0, 0.0, 0.0],
                    "commanding": True,
                    "not_ready": "",
                    "u_nom_ned_mps": [1.0, 0.0, 0.0],
                    "u_cmd_ned_mps": [1.0, 0.0, 0.0],
                    "action": "pass",
                    "qp_status": "not_run",
                    "soft_status": "not_run",
                    "solve_time_us": 0.0,
                    "compute_us": float(rng.uniform(300, 400)),
                    "reason": "",
                    "violation_mps": None,
                    "neighbors": nbs,
                    "threat": None,
                    "jitter_ms": float(rng.uniform()),
                    "events": [],
                },
            )
        log.close()
        write_s = time.perf_counter() - t0
        size_mb = path.stat().st_size / 1e6
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t1 = time.perf_counter()
        analyse(read(path), Path(tmp) / "report")
        analyse_s = time.perf_counter() - t1
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "minutes": minutes,
        "tick_hz": tick_hz,
        "neighbors": n_neighbors,
        "ticks": n_ticks,
        "log_mb": size_mb,
        "write_s": write_s,
        "analyse_s": analyse_s,
        "peak_rss_mb": rss1 / 1024,
        "rss_growth_mb": (rss1 - rss0) / 1024,
    }


def _soak_scenario(hours: float, neighbors: int, seed: int) -> Scenario:
    """Own vehicle holding a station at 30 m; `neighbors` straight ADS-B intruders, each
    passing it once (offset 30-500 m, 15-40 m/s, ±40 m in altitude) at evenly spread times,
    so they arrive inside the range gate, pass, and leave it: tracks come and go."""
    rng = np.random.default_rng(seed)
    duration = hours * 3600.0
    station = (0.0, 0.0, -30.0)
    intruders = []
    for i in range(neighbors):
        t_pass = 120.0 + (duration - 240.0) * (i + 0.5) / neighbors
        heading = rng.uniform(0.0, 2 * np.pi)
        speed = rng.uniform(15.0, 40.0)
        v = np.array([np.cos(heading), np.sin(heading), 0.0]) * speed
        offset = rng.uniform(30.0, 500.0) * np.array([-np.sin(heading), np.cos(heading), 0.0])
        p_pass = np.array(station) + offset + np.array([0.0, 0.0, rng.uniform(-40.0, 40.0)])
        p0 = p_pass - v * t_pass
        report = ReportModel(rate_hz=2.0, pos_noise_m=3.0, vel_noise_mps=0.5, seed=i)
        intruders.append(
            _straight_intruder(f"S{i:02d}", p0, v, report, 0xC20000 + i, f"SOAK{i:02d}")
        )
    return Scenario("soak", duration, 0.02, OwnSpec(station, station), tuple(intruders))


def _containers(obj: Any, depth: int = 3, seen: set[int] | None = None) -> int:
    """The largest container (list, dict, deque, set) reachable from `obj`'s attributes
    within `depth` levels: what would grow if something were unbounded."""
    seen = seen if seen is not None else set()
    if id(obj) in seen or depth < 0:
        return 0
    seen.add(id(obj))
    biggest = 0
    if isinstance(obj, dict | list | set | deque):
        biggest = len(obj)
        items = obj.values() if isinstance(obj, dict) else obj
        for item in itertools.islice(items, 200):
            biggest = max(biggest, _containers(item, depth - 1, seen))
    elif hasattr(obj, "__dict__") and not isinstance(obj, type):
        for value in vars(obj).values():
            biggest = max(biggest, _containers(value, depth - 1, seen))
    return biggest


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def bench_soak(
    cfg: CompanionConfig, hours: float = 2.0, neighbors: int = 50, window_min: float = 10.0
) -> list[dict[str, Any]]:
    """A long lockstep flight (full MAVLink byte path) with traffic coming and going; per
    `window_min` of simulated time: RSS, tracks, the largest container, tick compute."""
    import tempfile
    from pathlib import Path

    from .sitl import Lockstep

    scenario = _soak_scenario(hours, neighbors, seed=7)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        run = Lockstep(scenario, cfg, Path(tmp), record=False)
        steps = int(window_min * 60.0 / run.dt)
        wall0 = time.perf_counter()
        for w in range(math.ceil(scenario.duration_s / (window_min * 60.0))):
            compute: list[float] = []
            tracks: list[int] = []
            for _ in range(steps):
                run.step()
                compute.append(run.last_record["compute_us"] if run.last_record else 0.0)
                tracks.append(run.core.bank.n_tracks())
            rows.append(
                {
                    "sim_min": round((w + 1) * window_min, 1),
                    "rss_mb": round(_rss_mb(), 1),
                    "tracks_max": max(tracks),
                    "tracks_mean": round(float(np.mean(tracks)), 2),
                    "largest_container": _containers(run, depth=4),
                    "tick_p50_us": round(_pct(compute, 50), 1),
                    "tick_p99_us": round(_pct(compute, 99), 1),
                    "setpoints_sent": run.core.setpoints_sent,
                    "wall_s": round(time.perf_counter() - wall0, 1),
                }
            )
        run.finish()
    return rows
