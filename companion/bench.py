"""Benchmarks that print figures (never timed tests)."""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import EstimatorConfig, FilterConfig, QpConfig
from companion.core import intruders as im
from companion.core.barrier import NeighborEstimates, barrier_rows
from companion.core.filter import Action, SafetyFilter
from companion.core.intruders import IntruderMotion
from companion.core.observer import EstimatorBank
from companion.core.qp import make_backend
from companion.reports import ReportGenerator
from companion.scenario import ReportModel

Arr = NDArray[np.float64]


def _neighbor_sets(n: int, ticks: int, rng: np.random.Generator) -> list[NeighborEstimates]:
    """Neighbors 150-1500 m away, one closing head-on near its braking distance (QP active)."""
    sets = []
    for _ in range(ticks):
        r = rng.uniform(150.0, 1500.0, n)
        th = rng.uniform(0, 2 * np.pi, n)
        p = np.stack([r * np.cos(th), r * np.sin(th), rng.uniform(-5, 5, n)], axis=1)
        v = np.concatenate([rng.uniform(-10, 10, (n, 2)), np.zeros((n, 1))], axis=1)
        p[0] = [rng.uniform(95.0, 105.0), rng.uniform(-3, 3), 0.0]
        v[0] = [-10.0, 0.0, 0.0]
        b = rng.uniform(0.0, 5.0, n)
        sets.append(NeighborEstimates.constant_velocity(p, v, b, np.full(n, 0.5), np.zeros(n)))
    return sets


def _pct(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples), q)) if samples else float("nan")


def bench_tick(
    ns: Sequence[int] = (1, 2, 10, 50, 200),
    ticks: int = 2000,
    backends: Sequence[str] = ("piqp", "daqp"),
    seed: int = 7,
) -> list[dict[str, Any]]:
    """Per-tick cost of row assembly + QP (`SafetyFilter.step`) beside the bare solve."""
    rows_out: list[dict[str, Any]] = []
    p = np.zeros(3)
    v = np.array([8.0, 0.0, 0.0])
    u_nom = np.array([10.0, 0.0, 0.0])
    for backend in backends:
        cfg = FilterConfig(qp=QpConfig(backend=backend))  # type: ignore[arg-type]
        for n in ns:
            rng = np.random.default_rng(seed + n)
            sets = _neighbor_sets(n, ticks, rng)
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
                problem = filt.main_problem(p, v, target, rows.coef, rows.rhs, None)
                t1 = time.perf_counter_ns()
                bare.solve(problem)
                qp_us.append((time.perf_counter_ns() - t1) / 1e3)
            row: dict[str, Any] = {
                "backend": backend,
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


def format_table(rows: list[dict[str, Any]], columns: Sequence[str]) -> str:
    """Fixed-width text table of `rows` restricted to `columns`."""

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
        return str(v)

    body = [[cell(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(b[i]) for b in body)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True))]
    lines += ["  ".join(x.rjust(w) for x, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


ESTIMATION_MOTIONS = ("straight", "turning", "random_accel")


def _bench_motion(kind: str, seed: int) -> IntruderMotion:
    if kind == "straight":
        return im.Straight(np.array([0.0, 0.0, -100.0]), np.array([20.0, 5.0, 0.0]))
    if kind == "turning":
        return im.Turning(np.array([0.0, 0.0, -100.0]), 300.0, 20.0, phase_deg=float(seed * 37))
    return im.RandomAccel(
        np.array([0.0, 0.0, -100.0]), np.array([15.0, 0.0, 0.0]), 1.5, 3.0, 30.0, seed
    )


def estimation_case(
    estimator: EstimatorConfig,
    motion: str,
    report: ReportModel,
    velocity_error_mps: float,
    neighbor_accel_max_mps2: float,
    duration_s: float = 120.0,
    dt_s: float = 0.1,
    seed: int = 0,
) -> dict[str, Any]:
    """One intruder, one report model: error, one-interval prediction error, bound coverage."""
    truth = _bench_motion(motion, seed)
    gen = ReportGenerator("X", report, seed)
    bank = EstimatorBank(estimator, velocity_error_mps, neighbor_accel_max_mps2)
    steps = round(duration_s / dt_s) + 1
    p_true = np.zeros((steps, 3))
    errs: list[float] = []
    covered: list[bool] = []
    bounds: list[float] = []
    predictions: list[tuple[int, Arr]] = []
    horizon = round(1.0 / (report.rate_hz * dt_s))
    for k in range(steps):
        t = k * dt_s
        p_true[k] = truth.p_ned_m
        for rep in gen.poll(t, truth.p_ned_m, truth.v_ned_mps):
            if bank.ingest(rep, t).accepted:
                k_meas = round(rep.t_s / dt_s)
                pred = bank.predict_position("X", rep.t_s + horizon * dt_s)
                if pred is not None:
                    predictions.append((k_meas + horizon, pred))
        ids, est = bank.step(t)
        if ids:
            err = float(np.linalg.norm(est.p_ned_m[0] - truth.p_ned_m))
            errs.append(err)
            bounds.append(float(est.bound_m[0]))
            covered.append(err <= float(est.bound_m[0]))
        truth.step(dt_s)
    pred_err = [float(np.linalg.norm(p - p_true[k])) for k, p in predictions if k < steps]
    e = np.asarray(errs)
    return {
        "estimator": estimator.kind,
        "motion": motion,
        "rate_hz": report.rate_hz,
        "latency_s": report.latency_s,
        "noise_m": report.pos_noise_m,
        "dropout": report.dropout,
        "rmse_m": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
        "pred_err_m": float(np.mean(pred_err)) if pred_err else float("nan"),
        "coverage": float(np.mean(covered)) if covered else float("nan"),
        "bound_mean_m": float(np.mean(bounds)) if bounds else float("nan"),
        "rejected": int(sum(bank.rejected.values())),
    }


def estimation_grid(
    rates: Sequence[float] = (1.0, 5.0),
    latencies: Sequence[float] = (0.0, 0.5),
    noises: Sequence[float] = (0.0, 3.0),
    dropouts: Sequence[float] = (0.0, 0.3),
    motions: Sequence[str] = ESTIMATION_MOTIONS,
) -> list[tuple[str, ReportModel, int]]:
    """The seeded set of (motion, report model, seed) cases."""
    cases = []
    for i, (motion, rate, lat, noise, drop) in enumerate(
        itertools.product(motions, rates, latencies, noises, dropouts)
    ):
        model = ReportModel(
            rate_hz=rate,
            latency_s=lat,
            pos_noise_m=noise,
            vel_noise_mps=noise / 6.0,
            dropout=drop,
            seed=100 + i,
        )
        cases.append((motion, model, i))
    return cases


def bench_estimation(
    estimators: Sequence[str] = ("nn", "kalman"),
    velocity_error_mps: float = 1.0,
    neighbor_accel_max_mps2: float = 3.0,
    duration_s: float = 120.0,
    cases: Sequence[tuple[str, ReportModel, int]] | None = None,
) -> list[dict[str, Any]]:
    """NN observer and Kalman baseline side by side on the same seeded cases."""
    rows = []
    for motion, model, seed in cases if cases is not None else estimation_grid():
        for kind in estimators:
            cfg = EstimatorConfig(kind=kind)  # type: ignore[arg-type]
            rows.append(
                estimation_case(
                    cfg,
                    motion,
                    model,
                    velocity_error_mps,
                    neighbor_accel_max_mps2,
                    duration_s,
                    seed=seed,
                )
            )
    return rows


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
    duration_s: float = 20.0, n_intruders: int = 20, report_hz: float = 45.0
) -> list[dict[str, Any]]:
    """The daemon at 50 Hz against sim_bridge (another process) flooding ~1000 msg/s."""
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from companion.config import CompanionConfig, DaemonConfig, LinkConfig, TrafficConfig
    from companion.daemon import Daemon
    from companion.flightlog import read_ticks
    from companion.sitl import free_udp_port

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
        )

        async def measure() -> tuple[list[float], Daemon, float]:
            bare = await _bare_loop(duration_s / 2, 50.0)  # same process, same flood, no work
            async with Daemon(cfg, tmp_path) as d:
                t0 = time.monotonic()
                await asyncio.sleep(duration_s)
                elapsed = time.monotonic() - t0
            return bare, d, elapsed

        try:
            time.sleep(0.5)
            bare, daemon, elapsed = asyncio.run(measure())
        finally:
            sim.terminate()
            sim.wait(10)
        ticks = read_ticks(daemon.log.mcap_path) if daemon.log else []
    received = sum(daemon.core.decoder.received.values())
    compute = [r["compute_us"] for r in ticks]
    jitter = [r["jitter_ms"] for r in ticks]
    commanding = sum(r["commanding"] for r in ticks)
    return [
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
        },
        {
            "case": "daemon",
            "tick_hz": 50.0,
            "ticks": len(ticks),
            "msgs_per_s": received / elapsed,
            "tick_compute_p50_us": _pct(compute, 50),
            "tick_compute_p99_us": _pct(compute, 99),
            "jitter_p50_ms": _pct(jitter, 50),
            "jitter_p99_ms": _pct(jitter, 99),
            "overruns": daemon.overruns,
            "tracks": daemon.core.bank.n_tracks(),
            "commanding_share": commanding / max(len(ticks), 1),
        },
    ]


def bench_analyze(
    minutes: float = 60.0, n_neighbors: int = 20, tick_hz: float = 50.0
) -> dict[str, Any]:
    """Write a synthetic companion log (`minutes` at `tick_hz`, `n_neighbors` tracks) and time
    `companion analyze` on it: wall time and peak memory of the analysis alone."""
    import math
    import resource
    import tempfile
    from pathlib import Path

    from companion.flightlog import FlightLog
    from tools.flightdata import read
    from tools.report import analyse

    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "long.mcap"
        log = FlightLog(path)
        log.meta(0, {"config": {"barrier": {"r_h_m": 10.0, "r_v_m": 10.0}}})
        n_ticks = round(minutes * 60 * tick_hz)
        t0 = time.perf_counter()
        for k in range(n_ticks):
            t = k / tick_hz
            nbs = [
                {
                    "id": f"icao:{i:06X}",
                    "source": "adsb",
                    "p_est_ned_m": [500 * math.cos(t / 60 + i), 500 * math.sin(t / 60 + i), -50.0],
                    "v_est_ned_mps": [1.0, 2.0, 0.0],
                    "bound_m": 12.0,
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
                    "neighbors": nbs,
                    "threat": None,
                    "jitter_ms": float(rng.uniform()),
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
