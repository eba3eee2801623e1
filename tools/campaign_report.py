"""The HTML summary of a `companion campaign` (figures as PNG beside it and inline)."""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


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


def _table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return "–" if not math.isfinite(v) else f"{v:.4g}"
        return "–" if v is None else html.escape(str(v))

    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{fmt(r.get(c))}</td>" for c in columns) + "</tr>" for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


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
    fault_rows = [{"fault": k} | v for k, v in agg["faults"].items()]
    spec_arg = (
        doc["command"].split("--spec", 1)[1].split()[0] if "--spec" in doc["command"] else "SPEC"
    )
    worst_rows = [
        w | {"replay": f"companion campaign --spec {spec_arg} --replay {w['index']} --out DIR"}
        for w in doc["worst"]
    ]
    imgs = "".join(
        f"<h2>{html.escape(name)}</h2><img alt='{html.escape(name)}' "
        f"src='data:image/png;base64,{base64.b64encode(p.read_bytes()).decode()}'>"
        for name, p in figs
    )
    page = (
        "<!doctype html><html><head><meta charset='utf-8'>"
        f"<title>Campaign {html.escape(doc['spec']['name'])}</title><style>"
        "body{font-family:sans-serif;max-width:1200px;margin:auto}"
        "table{border-collapse:collapse;margin-bottom:1em}"
        "th,td{border:1px solid #ccc;padding:3px 6px;text-align:right}"
        "img{max-width:100%}</style></head><body>"
        f"<h1>Campaign {html.escape(doc['spec']['name'])}</h1>"
        f"<p>{doc['encounters']} encounters, {html.escape(doc['date'])}, "
        f"{html.escape(doc['machine'])}, {doc['elapsed_s']:.0f} s. "
        f"Command: <code>{html.escape(doc['command'])}</code></p>"
        "<h2>Methods, encounters inside the design envelope</h2>"
        + _table(method_rows, cols)
        + "<h2>Fault injection (first method)</h2>"
        + _table(
            fault_rows,
            [
                "fault",
                "expected",
                "encounters",
                "held",
                "violations",
                "bad_setpoints",
                "stale_setpoints",
            ],
        )
        + "<h2>Worst ten encounters (first method)</h2>"
        + _table(
            worst_rows, ["index", "class", "min_sep_m", "min_sep_ratio", "violation_s", "replay"]
        )
        + imgs
        + "</body></html>\n"
    )
    path = out / "index.html"
    path.write_text(page)
    return path
