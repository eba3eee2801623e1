"""`companion demo`: the paper's scenario with the full method, figures and a summary JSON."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from companion.config import CompanionConfig, load_config
from companion.core.observer import EstimatorBank
from companion.logs.flightlog import json_safe
from sim_bridge.offline import RunRecord, run_closed_loop
from sim_bridge.reports import ObservedNeighbors
from sim_bridge.scenario import Scenario, load_scenario

from . import CONFIGS, plots

DEFAULT_CONFIG = CONFIGS / "paper.toml"
DEFAULT_SCENARIO = CONFIGS / "scenarios" / "paper.toml"


def write_report(rec: RunRecord, out: Path, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Figures and summary.json for one run; returns the summary."""
    out.mkdir(parents=True, exist_ok=True)
    figures = [
        plots.trajectories(rec, out / "trajectories.png"),
        plots.estimates(rec, out / "estimates.png"),
        plots.barrier_values(rec, out / "barrier.png"),
        plots.estimation_error(rec, out / "estimation_error.png"),
    ]
    summary = rec.summary() | (extra or {})
    summary["figures"] = [f.name for f in figures]
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2) + "\n")
    return summary


def run_observed(
    scenario: Scenario, cfg: CompanionConfig, logger: logging.Logger | None = None
) -> tuple[RunRecord, EstimatorBank]:
    """Closed loop with the configured estimator on simulated reports (not truth)."""
    bank = EstimatorBank(
        cfg.estimator, cfg.barrier.velocity_error_mps, cfg.barrier.neighbor_accel_max_mps2
    )
    rec = run_closed_loop(
        scenario, cfg.filter, source=ObservedNeighbors(scenario, bank), logger=logger
    )
    return rec, bank


def run_demo(
    out: Path,
    config_path: Path = DEFAULT_CONFIG,
    scenario_path: Path = DEFAULT_SCENARIO,
    logger: logging.Logger | None = None,
) -> dict[str, Any]:
    """The paper scenario through the real daemon code path: `sim_bridge` and the companion
    exchanging MAVLink in lockstep; figures from the simulator's truth and the flight log."""
    from .sitl import Lockstep, run_record

    cfg = load_config(config_path)
    scenario = load_scenario(scenario_path)
    run = Lockstep(scenario, cfg, out)
    sitl = run.run()
    rec = run_record(scenario, run.cfg, out, out / "companion.mcap")
    extra = {
        "config": str(config_path),
        "path": "sitl-lockstep",
        "estimator": cfg.estimator.kind,
        "bound_model": cfg.estimator.bound,
        "sitl": {
            k: sitl[k]
            for k in (
                "ticks",
                "ticks_commanding",
                "tick_compute_p50_us",
                "tick_compute_p99_us",
                "qp_status_counts",
                "counters",
                "logs",
            )
        },
        "weight_norms": run.core.bank.weight_norms(),
    }
    return write_report(rec, out, extra)
