"""`companion demo`: the paper's scenario, figures and a summary JSON."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

from companion.config import FilterConfig, load_section, read_toml
from companion.offline import NeighborSource, RunRecord, run_closed_loop
from companion.scenario import load_scenario
from tools import plots

PACKAGE_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = PACKAGE_ROOT / "configs" / "paper.toml"
DEFAULT_SCENARIO = PACKAGE_ROOT / "configs" / "scenarios" / "paper.toml"


def load_filter_config(path: Path) -> FilterConfig:
    return load_section(FilterConfig, read_toml(path))


def json_safe(obj: Any) -> Any:
    """Replace non-finite floats by None so the JSON is standard."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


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


def run_demo(
    out: Path,
    config_path: Path = DEFAULT_CONFIG,
    scenario_path: Path = DEFAULT_SCENARIO,
    source: NeighborSource | None = None,
    logger: logging.Logger | None = None,
) -> dict[str, Any]:
    cfg = load_filter_config(config_path)
    scenario = load_scenario(scenario_path)
    rec = run_closed_loop(scenario, cfg, source=source, logger=logger)
    return write_report(rec, out, {"config": str(config_path), "estimator": "truth"})
