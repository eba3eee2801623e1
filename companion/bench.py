"""Benchmarks that print figures (never timed tests)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from companion.config import FilterConfig, QpConfig
from companion.core.barrier import NeighborEstimates, barrier_rows
from companion.core.filter import Action, SafetyFilter
from companion.core.qp import make_backend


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
        sets.append(NeighborEstimates(p, v, b, np.full(n, 0.5)))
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
            for est in sets[:20]:  # warm-up
                filt.step(p, v, u_nom, est)
            for est in sets:
                t0 = time.perf_counter_ns()
                res = filt.step(p, v, u_nom, est)
                tick_us.append((time.perf_counter_ns() - t0) / 1e3)
                if res.action is Action.PASS:
                    continue
                qp_ran += 1
                rows = barrier_rows(p, v, est, cfg.barrier, cfg.vehicle)
                problem = filt.main_problem(p, v, u_nom, rows.coef, rows.rhs, None)
                t1 = time.perf_counter_ns()
                bare.solve(problem)
                qp_us.append((time.perf_counter_ns() - t1) / 1e3)
            row: dict[str, Any] = {
                "backend": backend,
                "n": n,
                "ticks": ticks,
                "qp_share": qp_ran / ticks,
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
            return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
        return str(v)

    body = [[cell(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(b[i]) for b in body)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True))]
    lines += ["  ".join(x.rjust(w) for x, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)
