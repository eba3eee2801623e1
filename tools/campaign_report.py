"""The HTML summary of a `companion campaign` (figures as PNG beside it and inline)."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from .campaign import CLEAR_PASS_FACTOR, DEVIATION_HOLD_S, DEVIATION_MPS
from .page import REFUSED_DRAWS, Verdict, figures, number, section, table, write_page


def _share(m: dict[str, Any], key: str) -> str:
    """A rate `m[key]` as a percentage with its 95 % interval `m[key + "_ci"]`."""
    lo, hi = m[f"{key}_ci"]
    return (
        f"{number(100 * float(m[key]))} % (95 % interval "
        f"{number(100 * float(lo))}-{number(100 * float(hi))} %)"
    )


def _figures(out: Path, rows: list[dict[str, Any]], methods: list[str]) -> list[tuple[str, Path]]:
    figs = []
    inside = [r for r in rows if r["in_envelope"]]
    fig, ax = plt.subplots(figsize=(8, 4))
    bins = [0.1 * k for k in range(61)]
    for m in methods:
        v = [min(r["min_sep_ratio"], 6.0) for r in inside if r["method"] == m]
        if v:
            ax.hist(v, bins=bins, histtype="step", linewidth=1.5, label=f"{m} (n={len(v)})")
    ax.axvline(1.0, color="red", linestyle="--", label="r_min")
    ax.set_xlabel("min true separation / r_min (clipped at 6)")
    ax.set_ylabel("encounters")
    ax.set_title("Minimum separation, encounters inside the envelope")
    ax.legend()
    path = out / "min_separation.png"
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    figs.append(("Distribution of min separation / r_min", path))

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for m in methods:
        rs = [r for r in inside if r["method"] == m]
        axes[0].scatter(
            [r["params"].get("latency_s", 0.0) for r in rs],
            [min(r["min_sep_ratio"], 6.0) for r in rs],
            s=6,
            label=m,
        )
        axes[1].scatter(
            [r["params"].get("report_rate_hz", 0.0) for r in rs],
            [min(r["min_sep_ratio"], 6.0) for r in rs],
            s=6,
            label=m,
        )
    for ax, name in zip(
        axes, ("report latency, s (worst intruder)", "report rate, Hz"), strict=True
    ):
        ax.axhline(1.0, color="red", linestyle="--")
        ax.set_xlabel(name)
        ax.set_ylabel("min separation / r_min")
    axes[1].legend(fontsize=7)
    path = out / "separation_vs_reports.png"
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    figs.append(("Separation against the report model", path))
    return figs


def campaign_verdict(doc: dict[str, Any]) -> Verdict:
    """The method under test (the first) inside the design envelope: safe when none of its
    encounters lost separation by the simulator's truth; its goal rate and margin."""
    methods = doc["aggregate"]["methods"]
    first = doc["spec"]["methods"][0]
    m = methods.get(first)
    if not m or not m.get("encounters"):
        return Verdict(None, f"No encounter of {first} inside the envelope: nothing to judge")
    v = int(m["violations"])
    safe = v == 0
    head = (
        f"{'SAFE' if safe else 'NOT SAFE'}: {first} lost separation (true, below r_min) in "
        f"{v} of {m['encounters']} encounters inside the design envelope"
    )
    lines = [
        f"closest: {number(float(m['min_sep_ratio_min']))} r_min; median minimum separation "
        f"{number(float(m['min_sep_ratio_p50']))} r_min",
        f"goal reached in {number(100 * float(m['goal_rate']))} % of encounters; median time "
        f"overhead {number(float(m['time_overhead_p50_s']))} s",
    ]
    if m.get("risk_ratio") is not None:
        lo, hi = m["risk_ratio_ci"]
        lines.append(
            f"risk ratio {number(float(m['risk_ratio']))} (95 % interval "
            f"{number(float(lo))}-{number(float(hi))}) against {m['conflicts']} unmitigated "
            "losses"
        )
    if m.get("nuisance_rate") is not None:
        lines.append(
            f"nuisance: a deviation of ≥ {DEVIATION_MPS} m/s held ≥ {DEVIATION_HOLD_S} s in "
            f"{_share(m, 'nuisance_rate')} of {m['clear_passes']} "
            f"clear passes (≥ {CLEAR_PASS_FACTOR} r_min flown deaf)"
        )
    if m.get("nuisance_rate_with_velocity") is not None:
        lines.append(
            f"  of those whose reports carry a velocity: "
            f"{_share(m, 'nuisance_rate_with_velocity')} of {m['clear_passes_with_velocity']}"
        )
    for name, other in methods.items():
        if name != first:
            lines.append(
                f"{name}: {other['violations']} of {other['encounters']} lost separation, "
                f"goal {number(100 * float(other['goal_rate']))} %"
            )
    faults = doc["aggregate"].get("faults") or {}
    if faults:
        held = sum(int(f.get("held", 0)) for f in faults.values())
        total = sum(int(f.get("encounters", 0)) for f in faults.values())
        lines.append(f"fault injection: held in {held} of {total} faulted encounters")
    return Verdict(safe, head, lines)


def write_html(out: Path, doc: dict[str, Any], rows: list[dict[str, Any]]) -> Path:
    methods = list(doc["spec"]["methods"])
    figs = _figures(out, rows, methods)
    agg = doc["aggregate"]
    method_rows = [{"method": m} | v for m, v in agg["methods"].items()]
    cols = [
        "method", "encounters", "conflicts", "violations", "violation_rate", "goal_rate",
        "min_sep_ratio_min", "min_sep_ratio_p1", "min_sep_ratio_p50", "time_overhead_p50_s",
        "time_overhead_p95_s", "path_overhead_p50", "interventions_mean",
        "bound_coverage_mean", "bad_setpoints",
    ]  # fmt: skip
    field_cols = [
        "method", "risk_ratio", "risk_ratio_ci", "nmac", "nmac_unmitigated", "nmac_risk_ratio",
        "nmac_risk_ratio_ci", "clear_passes", "nuisance_rate", "nuisance_rate_ci",
        "clear_passes_with_velocity", "nuisance_rate_with_velocity",
        "lead_time_p50_s", "lead_time_p95_s", "non_conflicts", "intervened_non_conflicts_rate",
        "interventions_per_conflict", "intervention_s_per_conflict", "fallback_share",
        "slow_single_encounters", "slow_single_softened", "slow_single_softened_ticks",
        "slow_single_strong_encounters", "slow_single_strong_softened",
        "slow_single_certified_softened", "slow_single_certified_softened_ticks",
        "slow_single_strong_certified_softened",
    ]  # fmt: skip
    fault_rows = [{"fault": k} | v for k, v in agg["faults"].items()]
    spec_arg = (
        doc["command"].split("--spec", 1)[1].split()[0] if "--spec" in doc["command"] else "SPEC"
    )
    worst_rows = [
        w | {"replay": f"companion campaign --spec {spec_arg} --replay {w['index']} --out DIR"}
        for w in doc["worst"]
    ]
    fault_cols = [
        "fault", "expected", "encounters", "held", "violations", "bad_setpoints",
        "stale_setpoints",
    ]  # fmt: skip
    rejected = doc.get("rejected_draws") or {}
    refused = (
        f" {REFUSED_DRAWS} and drawn again: "
        f"{html.escape(', '.join(f'{k} ({v})' for k, v in rejected.items()))}."
        if rejected
        else ""
    )
    body = (
        f"<p>{doc['encounters']} encounters, {html.escape(doc['date'])}, "
        f"{html.escape(doc['machine'])}, {doc['elapsed_s']:.0f} s. "
        f"Command: <code>{html.escape(doc['command'])}</code>.{refused}</p>"
        + section("Methods, encounters inside the design envelope", table(method_rows, cols))
        + section(
            "The field's metrics: risk ratio against the same encounters flown deaf (95 % "
            f"interval), NMAC below r_min / 2, nuisance deviations (≥ {DEVIATION_MPS} m/s for "
            f"≥ {DEVIATION_HOLD_S} s) on clear passes (≥ {CLEAR_PASS_FACTOR} r_min flown deaf) "
            "with their lead time before the unmitigated closest approach, any intervention "
            "on non-conflicts",
            table(method_rows, field_cols),
        )
        + section("Fault injection (first method)", table(fault_rows, fault_cols))
        + section(
            "Worst ten encounters (first method)",
            table(
                worst_rows,
                ["index", "class", "min_sep_m", "min_sep_ratio", "violation_s", "replay"],
            ),
        )
        + figures(figs)
    )
    name = doc["spec"]["name"]
    return write_page(out / "index.html", f"Campaign {name}", campaign_verdict(doc), body)
