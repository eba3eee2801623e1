"""`companion replay`: recorded inputs through the same observer and filter, other parameters.

Inputs come from the run's `.tlog` (beside its MCAP log, same stem): every message the
companion received, stamped on the companion's own clock (`clock_unix0_us` in the log's
meta). Tick times come from the MCAP log. With the recorded configuration the replay
reproduces the recorded commands to numerical tolerance.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from pymavlink.dialects.v20 import common as M

from companion.config import CompanionConfig, load_section, redacted
from companion.errors import LogError
from companion.logs.flightlog import FlightLog, flight_parts, iter_log
from companion.runtime import CompanionCore

from .flightdata import read
from .report import analyse


def _tlog_messages(path: Path) -> list[tuple[int, Any]]:
    """(stamp_us, message) of every whole message; a cut tail is ignored."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise LogError(f"cannot read {path}: {exc.strerror}") from exc
    mav = M.MAVLink(None)
    mav.robust_parsing = True
    out: list[tuple[int, Any]] = []
    i = 0
    while i + 8 < len(raw):
        stamp = struct.unpack(">Q", raw[i : i + 8])[0]
        magic = raw[i + 8]
        if magic == 0xFD and i + 10 < len(raw):
            length = 12 + raw[i + 9] + (13 if raw[i + 10] & 0x01 else 0)  # header 10, CRC 2
        elif magic == 0xFE and i + 9 < len(raw):
            length = 8 + raw[i + 9]
        else:
            break
        frame = raw[i + 8 : i + 8 + length]
        if len(frame) < length:
            break
        for msg in mav.parse_buffer(frame) or []:
            if msg.get_type() != "BAD_DATA":
                out.append((stamp, msg))
        i += 8 + length
    return out


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in override.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def replay(log_path: Path, out: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Replay `log_path` with the recorded parameters updated by `overrides` (parsed TOML:
    only the sections and keys it names change)."""
    meta: dict[str, Any] = {}
    recorded: list[dict[str, Any]] = []
    for topic, rec in iter_log(log_path):
        if topic == "/companion/meta" and "config" in rec:
            meta = rec
        elif topic == "/companion/tick":
            recorded.append(rec)
    if "config" not in meta or "clock_unix0_us" not in meta:
        raise LogError(f"{log_path}: no recorded configuration and clock in its meta channel")
    recorded_cfg = load_section(CompanionConfig, meta["config"])
    cfg = load_section(CompanionConfig, _merge(meta["config"], overrides or {}))
    parts = flight_parts(log_path)
    tlog = parts[0].with_suffix(".tlog")
    msgs = [m for part in parts for m in _tlog_messages(part.with_suffix(".tlog"))]
    if not msgs:
        raise LogError(f"{tlog}: no recorded MAVLink input to replay")
    unix0 = int(meta["clock_unix0_us"])
    core = CompanionCore(cfg)
    core.set_utc_offset(unix0 * 1e-6)  # as recorded: Remote ID ages come out the same
    own = (cfg.link.vehicle_sysid, cfg.link.own_compid)
    out.mkdir(parents=True, exist_ok=True)
    log = FlightLog(out / "replay.mcap")
    log.meta(
        unix0 * 1000,
        {"config": redacted(cfg), "clock_unix0_us": unix0, "replay_of": str(log_path)},
    )
    k = 0
    diffs: list[float] = []
    mismatched = 0
    rows: list[tuple[float, list[float] | None, list[float] | None, float, float]] = []
    for rec in recorded:
        t = float(rec["t_s"])
        t_us = unix0 + round(t * 1e6)
        while k < len(msgs) and msgs[k][0] <= t_us:
            stamp, msg = msgs[k]
            k += 1
            if (msg.get_srcSystem(), msg.get_srcComponent()) == own:
                continue  # our own output
            buf = bytes(msg.get_msgbuf())
            t_rx = (stamp - unix0) * 1e-6
            if (
                msg.get_srcSystem() == cfg.link.upstream_sysid
                and msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
            ):
                core.handle_upstream(buf, t_rx)
            else:
                core.handle_vehicle(buf, t_rx)
        new = core.tick(t).record
        log.tick((unix0 + round(t * 1e6)) * 1000, new)
        a, b = rec["u_cmd_ned_mps"], new["u_cmd_ned_mps"]
        if (a is None) != (b is None):
            mismatched += 1
        elif a is not None and b is not None:
            diffs.append(float(np.max(np.abs(np.subtract(a, b)))))
        h_rec = [h for n in rec["neighbors"] if (h := n["h"]) is not None]
        h_new = [h for n in new["neighbors"] if (h := n["h"]) is not None]
        rows.append((t, a, b, min(h_rec, default=math.nan), min(h_new, default=math.nan)))
    log.meta(
        (unix0 + round(float(recorded[-1]["t_s"]) * 1e6)) * 1000 if recorded else unix0 * 1000,
        core.counters() | {"tick_overruns": 0, "replay": True},
    )
    log.close()
    _comparison(rows, out / "replay_vs_recorded.png")
    same_params = dataclasses.asdict(cfg) == dataclasses.asdict(recorded_cfg)
    summary = {
        "recorded_log": str(log_path),
        "same_parameters": same_params,
        "ticks": len(recorded),
        "commands_compared": len(diffs),
        "commanding_mismatches": mismatched,
        "max_command_difference_mps": max(diffs, default=0.0),
        "mean_command_difference_mps": float(np.mean(diffs)) if diffs else 0.0,
        "recorded_min_h": float(np.nanmin([r[3] for r in rows])) if rows else math.nan,
        "replayed_min_h": float(np.nanmin([r[4] for r in rows])) if rows else math.nan,
    }
    metrics = analyse(
        read(out / "replay.mcap"),
        out,
        title=f"Replay of {log_path.name}",
        replay=summary,
        extra_figures=[("Recorded against replayed", out / "replay_vs_recorded.png")],
    )
    return metrics


def _comparison(rows: list[tuple[float, Any, Any, float, float]], path: Path) -> None:
    t = np.array([r[0] for r in rows])
    nan3 = [math.nan] * 3
    a = np.array([r[1] or nan3 for r in rows])
    b = np.array([r[2] or nan3 for r in rows])
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True)
    ax1.plot(t, np.linalg.norm(a[:, :2], axis=1), color="0.4", label="recorded |u_h|")
    ax1.plot(t, np.linalg.norm(b[:, :2], axis=1), "--", color="tab:red", label="replayed |u_h|")
    ax1.set_ylabel("horizontal command [m/s]")
    ax2.plot(t, [r[3] for r in rows], color="0.4", label="recorded min h")
    ax2.plot(t, [r[4] for r in rows], "--", color="tab:red", label="replayed min h")
    ax2.axhline(0, color="k", lw=0.8)
    ax2.set_ylabel("min h_i (predicted separation margin)")
    ax2.set_xlabel("t [s]")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    ax1.set_title("recorded vs replayed")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
