"""`companion analyze`: figures, metrics.json and a self-contained report.html."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray

from companion.logs.flightlog import json_safe
from sim_bridge.truth import Truth

from .flightdata import ACTIONS, FlightData
from .page import Verdict, kv_table, number, section, table, write_page
from .page import figures as figure_html

Arr = NDArray[np.float64]
_COLORS = [
    "tab:blue",
    "tab:green",
    "tab:purple",
    "tab:orange",
    "tab:brown",
    "tab:pink",
    "tab:olive",
]


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _legend(ax: Any, **kw: Any) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def _truth_id(ident: str, truth: Truth, scenario_ids: dict[str, str]) -> str | None:
    return scenario_ids.get(ident) or (ident if ident in truth.tracks else None)


def _pct(x: Arr, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else math.nan


def analyse(
    fd: FlightData,
    out: Path,
    truth: Truth | None = None,
    truth_ids: dict[str, str] | None = None,
    title: str = "",
    replay: dict[str, Any] | None = None,
    extra_figures: Sequence[tuple[str, Path]] = (),
) -> dict[str, Any]:
    """Write figures, metrics.json and report.html for `fd`; returns the metrics. `replay`:
    the comparison of a replay with its recorded run (`tools.replay`), shown in the verdict."""
    out.mkdir(parents=True, exist_ok=True)
    truth_ids = truth_ids or {}
    own, cmd, ticks = fd.own.array(), fd.cmd.array(), fd.ticks.array()
    tracks = {k: v.rows.array() for k, v in fd.neighbors.items()}
    figures: list[tuple[str, Path]] = []
    metrics: dict[str, Any] = {
        "source": fd.kind,
        "log": str(fd.path),
        "records": fd.n_records,
        "notes": fd.notes,
        "log_damage": fd.damage,
    }
    if own.size:
        metrics["duration_s"] = float(own[-1, 0] - own[0, 0])

    # 1. trajectories
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    if own.size:
        ax.plot(own[:, 2], own[:, 1], color="tab:red", lw=2, label="own")
        _time_marks(ax, own[:, 0], own[:, 2], own[:, 1], "tab:red")
    for i, (ident, rows) in enumerate(tracks.items()):
        col = _COLORS[i % len(_COLORS)]
        ax.plot(
            rows[:, 2],
            rows[:, 1],
            ".",
            ms=2,
            color=col,
            label=f"{ident} ({fd.neighbors[ident].source})",
        )
        tid = _truth_id(ident, truth, truth_ids) if truth else None
        if truth and tid:
            ax.plot(
                truth.tracks[tid][:, 1], truth.tracks[tid][:, 0], "-", lw=0.8, color=col, alpha=0.6
            )
        if own.size and len(rows):  # where this neighbor came closest to us (estimated)
            at, sep = _estimated_separation(own, rows)
            c = int(np.argmin(sep))
            ax.plot(*zip(own[at[c], [2, 1]], rows[c, [2, 1]], strict=True), "--", color=col, lw=1)
            ax.plot(rows[c, 2], rows[c, 1], "x", color=col, ms=8)
            ax.annotate(f"closest, t = {rows[c, 0]:.0f} s", (rows[c, 2], rows[c, 1]), fontsize=7)
    if truth and "own" in truth.tracks:
        ax.plot(
            truth.tracks["own"][:, 1],
            truth.tracks["own"][:, 0],
            ":",
            color="k",
            lw=0.8,
            label="own truth",
        )
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    _legend(ax, fontsize=7)
    ax.set_title("trajectories (dots: estimates, lines: truth, x: closest)", fontsize=10)
    figures.append(("Trajectories", _save(fig, out / "trajectories.png")))

    # 2-3. h_i(t) and estimates vs truth / bound vs true error
    if any(np.isfinite(r[:, 5]).any() for r in tracks.values()):
        fig, ax = plt.subplots(figsize=(7.0, 3.6))
        for i, (ident, rows) in enumerate(tracks.items()):
            ax.plot(rows[:, 0], rows[:, 5], color=_COLORS[i % len(_COLORS)], label=ident)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("AI-CBF h_i")
        ax.grid(True, alpha=0.3)
        _legend(ax, fontsize=7)
        ax.set_title("barrier values h_i(t)")
        figures.append(("Barrier values", _save(fig, out / "barrier.png")))
        metrics["min_h"] = {k: json_safe(v.min_h) for k, v in fd.neighbors.items()}

    est_metrics: dict[str, Any] = {}
    if truth is not None and fd.kind == "companion":
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7.0, 6.0), sharex=True)
        for i, (ident, rows) in enumerate(tracks.items()):
            tid = _truth_id(ident, truth, truth_ids)
            if tid is None:
                continue
            col = _COLORS[i % len(_COLORS)]
            k = np.clip(np.searchsorted(truth.t_s, rows[:, 0]), 0, len(truth.t_s) - 1)
            err = np.linalg.norm(rows[:, 1:4] - truth.tracks[tid][k, :3], axis=1)
            ax1.plot(rows[:, 0], rows[:, 1], "--", color=col, label=f"{ident} north est.")
            ax1.plot(
                truth.t_s, truth.tracks[tid][:, 0], color=col, lw=0.8, label=f"{tid} north true"
            )
            ax2.plot(rows[:, 0], err, color=col, label=f"{ident} error")
            ax2.plot(rows[:, 0], rows[:, 4], ":", color=col, label=f"{ident} bound b_i")
            est_metrics[ident] = {
                "truth_id": tid,
                "rmse_m": float(np.sqrt(np.mean(err**2))),
                "bound_coverage": float(np.mean(err <= rows[:, 4])),
            }
        ax1.set_ylabel("north [m]")
        ax2.set_ylabel("position error [m]")
        ax2.set_xlabel("t [s]")
        for a in (ax1, ax2):
            a.grid(True, alpha=0.3)
            _legend(a, fontsize=6, ncol=2)
        ax1.set_title("estimated vs true neighbor positions; bound b_i vs true error")
        figures.append(("Estimates and bounds vs truth", _save(fig, out / "estimates.png")))
        metrics["estimation"] = est_metrics

    # 4. separation over time
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    sep_kind = "estimated"
    min_sep, worst_t, worst_id = math.inf, math.nan, ""

    def worst(t: Arr, sep: Arr, ident: str) -> None:
        nonlocal min_sep, worst_t, worst_id
        if sep.size and float(np.nanmin(sep)) < min_sep:
            j = int(np.nanargmin(sep))
            min_sep, worst_t, worst_id = float(sep[j]), float(t[j]), ident

    if truth is not None and "own" in truth.tracks:
        sep_kind = "true"
        for i, (tid, tr) in enumerate((k, v) for k, v in truth.tracks.items() if k != "own"):
            sep = np.linalg.norm(truth.tracks["own"][:, :3] - tr[:, :3], axis=1)
            worst(truth.t_s, sep, tid)
            ax.plot(truth.t_s, sep, color=_COLORS[i % len(_COLORS)], label=tid)
    elif own.size:
        for i, (ident, rows) in enumerate(tracks.items()):
            _, sep = _estimated_separation(own, rows)
            worst(rows[:, 0], sep, ident)
            ax.plot(rows[:, 0], sep, color=_COLORS[i % len(_COLORS)], label=ident)
    if fd.r_min_m is not None:
        ax.axhline(fd.r_min_m, color="tab:red", ls="--", label="r_min")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"{sep_kind} separation [m]")
    ax.grid(True, alpha=0.3)
    _legend(ax, fontsize=7)
    ax.set_title(f"{sep_kind} separation to each neighbor")
    figures.append(("Separation", _save(fig, out / "separation.png")))
    metrics["separation_kind"] = sep_kind
    metrics["min_separation_m"] = json_safe(min_sep)
    metrics["worst_t_s"] = json_safe(worst_t)
    metrics["worst_neighbor"] = worst_id
    metrics |= _goal(fd, own, truth)
    if fd.r_min_m is not None:
        metrics["r_min_m"] = fd.r_min_m

    # 5. nominal vs filtered command
    if cmd.size:
        fig, axes = plt.subplots(3, 1, figsize=(7.0, 6.0), sharex=True)
        for axis, (ax, name) in enumerate(zip(axes, ("north", "east", "down"), strict=True)):
            if np.isfinite(cmd[:, 1 + axis]).any():
                ax.plot(cmd[:, 0], cmd[:, 1 + axis], color="0.5", label="nominal")
            ax.plot(cmd[:, 0], cmd[:, 4 + axis], color="tab:red", lw=1, label="sent")
            ax.set_ylabel(f"v_{name} [m/s]")
            ax.grid(True, alpha=0.3)
        _legend(axes[0], fontsize=7)
        axes[-1].set_xlabel("t [s]")
        axes[0].set_title("velocity setpoints: nominal vs filtered")
        figures.append(("Commands", _save(fig, out / "commands.png")))
        metrics["setpoints"] = int(len(cmd)) * fd.cmd.stride

    # 6-8. interventions, QP, timing (companion logs)
    if fd.kind == "companion" and ticks.size:
        act = ticks[:, 1]
        intervening = (act >= 1) & (act <= 3)
        starts = np.flatnonzero(np.diff(np.concatenate([[0], intervening.astype(int)])) == 1)
        fig, ax = plt.subplots(figsize=(7.0, 2.4))
        for code, name in enumerate(ACTIONS):
            m = act == code
            ax.plot(ticks[m, 0], np.full(m.sum(), code), "|", ms=12, label=name)
        ax.set_yticks(range(len(ACTIONS)), ACTIONS)
        ax.set_xlabel("t [s]")
        ax.set_title("filter action per tick (intervention timeline)")
        figures.append(("Interventions", _save(fig, out / "interventions.png")))
        fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(10.0, 3.2))
        ax1.bar(list(fd.qp_status), list(fd.qp_status.values()))
        ax1.set_title("QP status")
        ax1.tick_params(axis="x", rotation=45, labelsize=7)
        solve = ticks[ticks[:, 2] > 0, 2]
        _hist(ax2, solve, "QP solve time [µs]")
        _hist(ax3, ticks[:, 4], "tick jitter [ms]")
        figures.append(("QP and timing", _save(fig, out / "timing.png")))
        metrics |= {
            "ticks": fd.n_records,
            "commanding_share": fd.commanding / max(fd.n_records, 1),
            "actions": dict(fd.actions),
            "qp_status_counts": dict(fd.qp_status),
            "interventions": int(starts.size),
            "intervention_time_s": float(
                intervening.sum() * fd.ticks.stride * np.median(np.diff(ticks[:, 0]))
            )
            if len(ticks) > 1
            else 0.0,
            "qp_solve_p50_us": _pct(solve, 50),
            "qp_solve_p99_us": _pct(solve, 99),
            "tick_compute_p50_us": _pct(ticks[:, 3], 50),
            "tick_compute_p99_us": _pct(ticks[:, 3], 99),
            "tick_jitter_p99_ms": _pct(ticks[:, 4], 99),
        }
        if fd.final_counters:
            metrics["counters"] = fd.final_counters
    metrics["neighbors"] = {
        k: {"source": v.source, "samples": len(v.rows) * v.rows.stride}
        for k, v in fd.neighbors.items()
    }
    if fd.commands:
        metrics["vehicle_commands"] = dict(fd.commands)
    if replay is not None:
        metrics["replay"] = json_safe(replay)
        figures = figures + list(extra_figures)
    metrics = json_safe(metrics)
    verdict = flight_verdict(metrics)
    metrics["verdict"] = dataclasses.asdict(verdict)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    title = title or f"Flight report: {fd.path.name}"
    _html(out / "report.html", title, metrics, verdict, figures)
    return metrics


def _goal(fd: FlightData, own: Arr, truth: Truth | None) -> dict[str, Any]:
    """Whether and when the own vehicle came within the goal's arrival radius (goal mode
    with a recorded configuration only: otherwise the log does not say what the goal was)."""
    cfg = fd.config or {}
    daemon, goal_cfg = cfg.get("daemon", {}), cfg.get("goal", {})
    if daemon.get("mode") != "goal" or "destination_ned_m" not in daemon:
        return {}
    goal = np.asarray(daemon["destination_ned_m"], dtype=float)
    radius = float(goal_cfg.get("arrive_radius_m", 1.0))
    if truth is not None and "own" in truth.tracks:
        t, p = truth.t_s, truth.tracks["own"][:, :3]
    elif own.size:
        t, p = own[:, 0], own[:, 1:4]
    else:
        return {}
    at = np.flatnonzero(np.linalg.norm(p - goal, axis=1) < radius)
    return {"goal_reached": bool(at.size), "time_to_goal_s": float(t[at[0]]) if at.size else None}


def flight_verdict(m: dict[str, Any]) -> Verdict:
    """Safe or not against r_min, by the true separation when there is ground truth (else
    the estimated one, and it says so); the worst moment; what the filter did; the goal;
    for a replay what changed against the recorded run."""
    r_min, sep = m.get("r_min_m"), m.get("min_separation_m")
    kind = m.get("separation_kind", "estimated")
    lines: list[str] = []
    if r_min is None or sep is None or not math.isfinite(float(sep)):
        safe, head = None, "Safety cannot be judged: no r_min or no separation in this log"
    else:
        safe = float(sep) >= float(r_min)
        head = (
            f"{'SAFE' if safe else 'NOT SAFE'}: minimum {kind} separation "
            f"{number(float(sep))} m {'≥' if safe else '<'} r_min {number(float(r_min))} m "
            f"({number(float(sep) / float(r_min))} r_min)"
        )
        if safe and m.get("log_damage"):
            safe = None
            head = "Safety cannot be judged: the log is damaged. On what could be read, " + head
            lines += [f"lost: {what}" for what in m["log_damage"]]
        if kind != "true":
            lines.append("estimated from the companion's own estimates: no ground truth given")
        min_h = min((h for h in (m.get("min_h") or {}).values() if h is not None), default=None)
        if safe and min_h is not None and min_h < 0.0:
            lines.append(
                f"h went below 0 (min {number(min_h)} m): the certificate's margin, which "
                "counts the estimate's whole error bound and the braking distance, ran out "
                "for a while; the separation itself stayed ≥ r_min"
            )
        if m.get("worst_neighbor"):
            lines.append(
                f"worst moment: t = {number(float(m['worst_t_s']))} s, "
                f"neighbor {m['worst_neighbor']}"
            )
    acts = m.get("actions") or {}
    if acts:
        total = sum(acts.values()) or 1
        why = {"filter": "barrier QP", "softened": "softened fallback", "brake": "brake"}
        parts = [
            f"{label} on {number(100 * acts.get(name, 0) / total)} % of ticks"
            for name, label in why.items()
            if acts.get(name)
        ]
        lines.append(
            f"the filter changed the mission's command for "
            f"{number(float(m.get('intervention_time_s', 0.0)))} s in "
            f"{m.get('interventions', 0)} episode(s): {', '.join(parts)}"
            if parts
            else "the filter never changed the mission's command"
        )
    if "goal_reached" in m:
        lines.append(
            f"goal reached at t = {number(float(m['time_to_goal_s']))} s"
            if m["goal_reached"]
            else "goal not reached"
        )
    rp = m.get("replay")
    if rp:
        head = f"Replay (open loop), the recorded flight: {head}"
        lines.append(
            "open loop: the recorded trajectory does not react to the replayed commands, so "
            "separations are the recorded ones and h is the replayed filter's prediction"
        )
        lines.append(
            ("same parameters as recorded" if rp["same_parameters"] else "parameters changed")
            + f": command differs by up to {number(rp['max_command_difference_mps'])} m/s; "
            f"min h recorded {number(rp['recorded_min_h'])} → replayed "
            f"{number(rp['replayed_min_h'])} m; {rp['commanding_mismatches']} ticks where "
            "one commanded and the other did not"
        )
    lines += [f"note: {n}" for n in m.get("notes", [])]
    return Verdict(safe, head, lines)


def _estimated_separation(own: Arr, rows: Arr) -> tuple[NDArray[np.intp], Arr]:
    """For each of a neighbor's rows (t, p…), the own sample at or after it and the distance
    between the two positions."""
    at = np.clip(np.searchsorted(own[:, 0], rows[:, 0]), 0, len(own) - 1)
    return at, np.linalg.norm(own[at, 1:4] - rows[:, 1:4], axis=1)


def _time_marks(ax: Any, t: Arr, x: Arr, y: Arr, color: str, every_s: float = 10.0) -> None:
    """A dot and its time every `every_s` seconds along a path."""
    if len(t) < 2:
        return
    marks = np.arange(np.ceil(t[0] / every_s) * every_s, t[-1], every_s)
    for tm in marks:
        k = int(np.searchsorted(t, tm).clip(0, len(t) - 1))
        ax.plot(x[k], y[k], "o", color=color, ms=3)
        label = f"{tm:.0f} s"
        ax.annotate(label, (x[k], y[k]), fontsize=6, xytext=(3, 3), textcoords="offset points")


def _hist(ax: Any, values: Arr, title: str) -> None:
    """A histogram over the bulk of the samples (to their 99.5th percentile), the tail
    beyond it counted in the title rather than stretching the axis."""
    ax.set_title(title)
    if values.size == 0:
        return
    hi = float(np.percentile(values, 99.5))
    lo = float(values.min())
    ax.hist(values, bins=40, range=(lo, hi if hi > lo else lo + 1.0))
    beyond = int(np.count_nonzero(values > hi))
    if beyond:
        ax.set_title(f"{title}\n({beyond} samples beyond {hi:.3g})", fontsize=9)


_SUMMARY_KEYS = (
    ("duration_s", "duration, s"),
    ("min_separation_m", "min separation, m"),
    ("r_min_m", "r_min, m"),
    ("ticks", "ticks"),
    ("commanding_share", "commanding, share of ticks"),
    ("interventions", "interventions"),
    ("intervention_time_s", "intervening, s"),
    ("actions", "actions (ticks)"),
    ("qp_status_counts", "QP status (ticks)"),
    ("min_h", "min h per neighbor, m"),
    ("qp_solve_p50_us", "QP solve p50, µs"),
    ("qp_solve_p99_us", "QP solve p99, µs"),
    ("tick_compute_p50_us", "tick compute p50, µs"),
    ("tick_compute_p99_us", "tick compute p99, µs"),
    ("tick_jitter_p99_ms", "tick jitter p99, ms"),
    ("setpoints", "setpoints"),
    ("vehicle_commands", "vehicle commands"),
)


def _html(
    path: Path,
    title: str,
    metrics: dict[str, Any],
    verdict: Verdict,
    figs: list[tuple[str, Path]],
) -> None:
    summary = {label: metrics[k] for k, label in _SUMMARY_KEYS if k in metrics}
    neighbors = [{"neighbor": k} | v for k, v in metrics.get("neighbors", {}).items()]
    estimation = [{"neighbor": k} | v for k, v in metrics.get("estimation", {}).items()]
    replay, counters = metrics.get("replay"), metrics.get("counters")
    body = (  # the verdict (write_page), the pictures, then the tables; no empty section
        figure_html(figs)
        + section("Flight", kv_table(summary))
        + section("Neighbors", table(neighbors, ["neighbor", "source", "samples"]))
        + section(
            "Estimation against ground truth",
            table(estimation, ["neighbor", "truth_id", "rmse_m", "bound_coverage"]),
        )
        + section("Replay against the recorded run", kv_table(replay) if replay else "")
        + section("Counters at exit", kv_table(counters) if counters else "")
    )
    write_page(path, title, verdict, body)
