"""The paper's figures from a `RunRecord`: trajectories, estimates vs truth, h_i(t).

Each function writes one PNG and returns its path. matplotlib runs headless (Agg).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle

from sim_bridge.offline import RunRecord

_COLORS = ["tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink"]


def trajectories(rec: RunRecord, path: Path) -> Path:
    """Fig. 1: own (red) and intruder tracks in the north-east plane, closest approaches marked."""
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    own = rec.p_own_ned_m
    ax.plot(own[:, 1], own[:, 0], color="tab:red", lw=2, label="local UAV")
    ax.plot(own[0, 1], own[0, 0], "o", color="tab:red")
    ax.plot(rec.goal_ned_m[1], rec.goal_ned_m[0], "*", color="tab:red", ms=14, label="destination")
    for i, ident in enumerate(rec.intruder_ids):
        col = _COLORS[i % len(_COLORS)]
        tr = rec.p_true_ned_m[:, i]
        ax.plot(tr[:, 1], tr[:, 0], color=col, lw=1.5, label=ident)
        k = int(np.argmin(rec.protection_m[:, i]))
        ax.add_patch(Circle((tr[k, 1], tr[k, 0]), rec.r_min_m, color=col, alpha=0.25))
        ax.plot([own[k, 1], tr[k, 1]], [own[k, 0], tr[k, 0]], ":", color=col)
        ax.annotate(f"t={rec.t_s[k]:.1f}s", (tr[k, 1], tr[k, 0]), fontsize=8, color=col)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{rec.scenario}: trajectories (shaded: r_min at closest approach)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def barrier_values(rec: RunRecord, path: Path) -> Path:
    """Fig. 3: h_i(t) for every neighbor, and the true separation margin ‖d‖_Q − r_min."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7.0, 5.6), sharex=True)
    for i, ident in enumerate(rec.intruder_ids):
        col = _COLORS[i % len(_COLORS)]
        ax1.plot(rec.t_s, rec.h[:, i], color=col, label=f"h for {ident}")
        ax2.plot(rec.t_s, rec.protection_m[:, i] - rec.r_min_m, color=col, label=ident)
    for ax in (ax1, ax2):
        ax.axhline(0.0, color="k", lw=0.8)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    ax1.set_ylabel("AI-CBF h_i")
    ax2.set_ylabel("true ‖p − p_i‖_Q − r_min [m]")
    ax2.set_xlabel("t [s]")
    ax1.set_title(f"{rec.scenario}: barrier values (estimate) and true margin")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def estimates(rec: RunRecord, path: Path) -> Path:
    """Fig. 2: estimated vs true neighbor positions (north and east over time)."""
    fig, axes = plt.subplots(2, 1, figsize=(7.0, 5.6), sharex=True)
    for i, ident in enumerate(rec.intruder_ids):
        col = _COLORS[i % len(_COLORS)]
        for ax, k, name in ((axes[0], 0, "north"), (axes[1], 1, "east")):
            ax.plot(rec.t_s, rec.p_true_ned_m[:, i, k], color=col, label=f"{ident} true")
            ax.plot(
                rec.t_s,
                rec.p_est_ned_m[:, i, k],
                "--",
                color=col,
                alpha=0.8,
                label=f"{ident} estimate",
            )
            ax.set_ylabel(f"{name} [m]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    axes[1].set_xlabel("t [s]")
    axes[0].set_title(f"{rec.scenario}: estimated vs true neighbor positions")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def estimation_error(rec: RunRecord, path: Path) -> Path:
    """Position estimation error ‖p̂_i − p_i‖ and the bound b_i over time."""
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    err = np.linalg.norm(rec.p_est_ned_m - rec.p_true_ned_m, axis=2)
    for i, ident in enumerate(rec.intruder_ids):
        col = _COLORS[i % len(_COLORS)]
        ax.plot(rec.t_s, err[:, i], color=col, label=f"{ident} error")
        ax.plot(rec.t_s, rec.bound_m[:, i], ":", color=col, label=f"{ident} bound b_i")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error [m]")
    ax.set_yscale("symlog", linthresh=1e-2)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{rec.scenario}: estimation error and bound")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
