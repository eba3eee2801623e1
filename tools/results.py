"""`companion results`: `docs/results.md` from the `--json` output of the benchmarks and the
`campaign.json` of campaigns, so no figure is copied by hand. Each input names the
command, date, machine and code revision that produced it; the tables say them."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from companion.errors import ConfigError

from .page import REFUSED_DRAWS, number

Doc = dict[str, Any]


def _cell(v: Any, key: str = "") -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int | float):
        return number(float(v), key)
    return str(v)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _source(doc: Doc) -> str:
    p = doc.get("provenance", doc)
    return (
        f"`{p.get('command', '?')}` — {p.get('date', '?')}, code {p.get('code', '?')}, "
        f"{p.get('machine', '?')}"
    )


def _wall(doc: Doc) -> str:
    took = doc.get("elapsed_s")
    return f" It took {took / 60:.1f} min of wall time." if took is not None else ""


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def _ci(x: float | None, ci: Sequence[float] | None) -> str:
    if x is None:
        return "–"
    return _pct(x) + (f" ({100 * ci[0]:.0f}-{100 * ci[1]:.0f} %)" if ci else "")


def _slow_single(m: dict[str, Any]) -> str:
    """Encounters with a softened tick beside one intruder slower than us, of those whose
    simulated vehicle is no weaker than configured, and of both with a softened tick at
    which the certificate held (h ≥ 0; where campaign.json has them)."""
    if "slow_single_encounters" not in m:
        return "–"
    out = f"{m['slow_single_softened']} of {m['slow_single_encounters']}"
    if "slow_single_strong_encounters" in m:
        out += (
            f" ({m['slow_single_strong_softened']} of {m['slow_single_strong_encounters']} "
            "with limits ≥ configured"
        )
        if "slow_single_certified_softened" in m:
            out += (
                f"; {m['slow_single_certified_softened']} "
                f"({m['slow_single_strong_certified_softened']}) at a tick with h ≥ 0"
            )
        out += ")"
    return out


def campaign(doc: Doc) -> str:
    """One campaign: a row per method (the first is ours)."""
    name = doc["spec"].get("name", "campaign")
    rows = []
    for method, m in doc["aggregate"]["methods"].items():
        rows.append(
            [
                method,
                _cell(m["encounters"]),
                f"{m['violations']} ({_pct(m['violation_rate'])})",
                _pct(m["goal_rate"]),
                " / ".join(_cell(m.get(f"min_sep_ratio_{q}")) for q in ("min", "p1", "p50")),
                _cell(m.get("time_overhead_p50_s")),
                _pct(m.get("path_overhead_p50")),
                _ci(m.get("nuisance_rate"), m.get("nuisance_rate_ci"))
                + f" of {m.get('clear_passes', 0)}",
                _ci(m.get("nuisance_rate_with_velocity"), m.get("nuisance_rate_with_velocity_ci"))
                + f" of {m.get('clear_passes_with_velocity', '?')}",
                _cell(m.get("lead_time_p50_s")),
                _slow_single(m),
            ]
        )
    header = [
        "method", "encounters", "lost separation", "goal", "min sep / r_min (min / p1 / p50)",
        "time overhead p50, s", "path overhead p50", "nuisance (95 %) of clear passes",
        "... of those with velocity in the reports", "lead time p50, s",
        "one intruder slower than us: encounters with a softened tick",
    ]  # fmt: skip
    rejected = doc.get("rejected_draws") or {}
    note = (
        f"\n\n{REFUSED_DRAWS}: " + ", ".join(f"{k} {v}" for k, v in rejected.items())
        if rejected
        else ""
    )
    return f"## Campaign `{name}`\n\n{_source(doc)}.{_wall(doc)}\n\n{_table(header, rows)}{note}\n"


def search(doc: Doc) -> str:
    """`companion campaign --search`: the worst encounter found within the budget."""
    w = doc["worst"]
    row = [
        doc["method"], _cell(doc["budget"]), _cell(w["min_sep_ratio"]), w["class"],
        "inside" if w["in_envelope"] else "outside", _cell(w["found_at_flight"]),
        _cell(doc["invalid_flights"]), _cell(doc["violation_found"]),
    ]  # fmt: skip
    header = [
        "method", "flights", "worst min sep / r_min", "class", "envelope", "found at flight",
        "not flown (cannot happen)", "loss of separation found",
    ]  # fmt: skip
    reasons = ", ".join(f"{k} {v}" for k, v in doc.get("invalid_reasons", {}).items())
    note = f"\n\nNot flown: {reasons}" if reasons else ""
    return (
        f"## Falsification search ({doc['method']})\n\n{_source(doc)}.{_wall(doc)}\n\n"
        f"{_table(header, [row])}{note}\n"
    )


def bench_tick(doc: Doc) -> str:
    """`companion bench tick --json`: tick cost beside the bare solve."""
    rows = [
        [
            r["backend"], r["kind"], _cell(r["n"]), _cell(r["tick_p50_us"]),
            _cell(r["tick_p99_us"]), _cell(r.get("qp_p50_us")), _cell(r.get("overhead_ratio_p50")),
        ]
        for r in doc["rows"]
    ]  # fmt: skip
    header = ["backend", "tick", "N", "tick p50, µs", "tick p99, µs", "QP p50, µs", "tick / QP"]
    return f"## Tick cost\n\n{_source(doc)}\n\n{_table(header, rows)}\n"


def bench_lockstep(doc: Doc) -> str:
    """`companion bench lockstep --json`: simulated seconds per wall second."""
    keys = list(doc["rows"][0])
    rows = [[_cell(r[k], k) for k in keys] for r in doc["rows"]]
    return f"## Lockstep speed\n\n{_source(doc)}\n\n{_table(keys, rows)}\n"


def bench_estimation(doc: Doc) -> str:
    """`companion bench estimation --json`: one-report-ahead error per motion and report
    rate, each estimator's mean over the cases and its ratio to the CV Kalman filter tuned
    in hindsight on that motion; the worst bound coverage."""
    from .bench import KALMAN_HINDSIGHT, summarise_estimation

    summary = summarise_estimation(doc["rows"])
    tuned = {(r["motion"], r["rate_hz"]): r for r in summary if r["estimator"] == KALMAN_HINDSIGHT}
    rows = []
    for r in summary:
        ref = tuned.get((r["motion"], r["rate_hz"]))
        ratio = r["pred_err_m"] / ref["pred_err_m"] if ref and ref["pred_err_m"] else None
        rows.append(
            [
                r["motion"], _cell(r["rate_hz"]), r["estimator"], _cell(r["cases"]),
                _cell(r["pred_err_m"], "pred_err_m"), _cell(ratio), _cell(r["coverage"]),
            ]
        )  # fmt: skip
    header = [
        "motion", "reports, Hz", "estimator", "cases", "prediction error, m",
        "/ hindsight-tuned Kalman", "worst bound coverage",
    ]  # fmt: skip
    baselines = sorted({r["baseline"] for r in doc["rows"] if r["estimator"] == KALMAN_HINDSIGHT})
    note = "Hindsight-tuned Kalman filter: " + "; ".join(baselines) if baselines else ""
    return f"## Estimation\n\n{_source(doc)}\n\n{_table(header, rows)}\n\n{note}\n"


def bench_structured(doc: Doc) -> str:
    """`companion bench structured --json`: repeating motion predicted 1-3 s ahead, each
    estimator's mean error and its ratio to the best model-based one."""
    from .bench import MODEL_BASED, summarise_structured

    rows = [
        [
            r["motion"], _cell(r["horizon_s"]), r["estimator"], _cell(r["cases"]),
            _cell(r["pred_err_m"], "pred_err_m"), _cell(r["vs_model_based"]),
            _cell(r["coverage"]),
        ]
        for r in summarise_structured(doc["rows"])
    ]  # fmt: skip
    header = [
        "motion", "horizon, s", "estimator", "cases", "prediction error, m",
        f"/ best of {', '.join(MODEL_BASED)}", "worst bound coverage",
    ]  # fmt: skip
    return f"## Structured motion\n\n{_source(doc)}\n\n{_table(header, rows)}\n"


def bench_loop(doc: Doc) -> str:
    """`companion bench loop --json`: the daemon's receive path and tick under a flood."""
    keys = ["case", "msgs_per_s", "tick_compute_p50_us", "tick_compute_p99_us",
            "jitter_p99_ms", "overruns", "tracks"]  # fmt: skip
    rows = [[_cell(r.get(k), k) for k in keys] for r in doc["rows"]]
    title = f"## Daemon under a MAVLink flood (estimator `{doc.get('estimator', '?')}`)"
    return f"{title}\n\n{_source(doc)}\n\n{_table(keys, rows)}\n"


def bench_codec(doc: Doc) -> str:
    """`companion bench codec --json`: one datagram's decode, pymavlink beside ours."""
    keys = ["message", "bytes", "pymavlink_us", "fastcodec_us", "speedup"]
    rows = [[_cell(r[k], k) for k in keys] for r in doc["rows"]]
    return f"## MAVLink decode\n\n{_source(doc)}\n\n{_table(keys, rows)}\n"


def _kind(doc: Doc) -> Callable[[Doc], str]:
    if "aggregate" in doc and "spec" in doc:
        return campaign
    if "best_so_far" in doc and "worst" in doc:
        return search
    rows = doc.get("rows") or [{}]
    if "overhead_ratio_p50" in rows[0]:
        return bench_tick
    if "sim_per_wall" in rows[0]:
        return bench_lockstep
    if doc.get("bench") == "structured":
        return bench_structured
    if "pred_err_m" in rows[0]:
        return bench_estimation
    if "msgs_per_s" in rows[0]:
        return bench_loop
    if "fastcodec_us" in rows[0]:
        return bench_codec
    raise ConfigError(
        "not a campaign.json or search-<method>.json, nor `bench tick`, `bench lockstep`, "
        "`bench estimation`, `bench structured`, `bench loop` or `bench codec` output"
    )


def render(paths: Sequence[Path]) -> str:
    """The results page for `paths` (each a JSON document), in the order given."""
    parts = [
        "# Measured figures\n",
        "Generated by `companion results` from the JSON the benchmarks and campaigns wrote "
        "(`make results` reruns them); edit nothing here by hand. Figures measured before "
        "the generator existed are in `results-archive.md`, as transcribed then.\n",
    ]
    for path in paths:
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path}: cannot read as JSON: {exc}") from exc
        try:
            parts.append(_kind(doc)(doc))
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from exc
    return "\n".join(parts)
