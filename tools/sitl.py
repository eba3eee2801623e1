"""`companion sitl`: a scenario flown by the daemon against `sim_bridge`.

Real time: two OS processes (`sim-bridge`, `companion run`) talking MAVLink over loopback
UDP. `--lockstep`: the same `SimBridge` and `CompanionCore` code, the same MAVLink bytes in
both directions, stepped together on one simulated clock (a 60 s encounter in seconds).
The summary is computed from the simulator's ground truth and the companion's flight log.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tomli_w
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from companion.config import MQTT_PASSWORD_ENV, REDACTED, CompanionConfig, redacted
from companion.core.barrier import q_distance
from companion.errors import VehicleCommandError
from companion.geodesy import LocalFrame
from companion.logs.flightlog import FlightLog, iter_log, json_safe
from companion.logs.record import TickRecord
from companion.runtime import CompanionCore
from sim_bridge.core import SimBridge
from sim_bridge.offline import RunRecord
from sim_bridge.scenario import Scenario
from sim_bridge.truth import read_truth

from .gcs import MissionUpload, upload_over


def sitl_config(
    scenario: Scenario, cfg: CompanionConfig, vehicle_url: str, out: Path
) -> CompanionConfig:
    """The companion configuration for a scenario: its goal, offboard requested, logs in out
    (monitor mode stays monitor: what it would have done, commanding nothing; a scenario with
    a mission is flown by the autopilot, the companion in shield mode)."""
    mode: Literal["shield", "goal"] = "shield" if scenario.own.mission_ned_m else "goal"
    daemon = dataclasses.replace(
        cfg.daemon,
        mode="monitor" if cfg.daemon.mode == "monitor" else mode,
        destination_ned_m=scenario.own.goal_ned_m,
        request_offboard=True,
        log_dir=str(out),
    )
    link = dataclasses.replace(cfg.link, vehicle=vehicle_url)
    return dataclasses.replace(cfg, daemon=daemon, link=link)


@dataclass
class LinkFaults:
    """What the lockstep link does at a given time (fault injection)."""

    drop_to_companion: bool = False
    drop_to_vehicle: bool = False


class Lockstep:
    """`SimBridge` and `CompanionCore` stepped together; every byte crosses as MAVLink."""

    def __init__(
        self,
        scenario: Scenario,
        cfg: CompanionConfig,
        out: Path,
        faults: Callable[[float], LinkFaults] | None = None,
        record: bool = True,
        tamper: Callable[[float, bytes], list[bytes]] | None = None,
        clock: Callable[[float], float] | None = None,
    ) -> None:
        """`record`: write the flight log and truth CSV (campaigns measure in memory instead).
        `tamper(t, pkt)`: what the companion receives instead of a simulator packet (fault
        injection: drop, alter, duplicate). `clock(t)`: the companion's clock at simulated
        time t (a host clock jump)."""
        self.out = out
        self.scenario = scenario
        self.cfg = sitl_config(scenario, cfg, "lockstep", out)
        self.sim = SimBridge(scenario, self.cfg.vehicle, out / "truth.csv" if record else None)
        self.core = CompanionCore(self.cfg)
        # The companion learns UTC from the vehicle's SYSTEM_TIME, as in flight; the logs'
        # clock is the same UTC.
        self._epoch_us = round(self.sim.utc0_s * 1e6)
        self.log: FlightLog | None = None
        if record:
            out.mkdir(parents=True, exist_ok=True)
            self.log = FlightLog(out / "companion.mcap", out / "companion.tlog")
            self.log.meta(
                self._epoch_us * 1000,
                {
                    "config": redacted(self.cfg),
                    "lockstep": True,
                    "clock_unix0_us": self._epoch_us,
                },
            )
        self.faults = faults or (lambda t: LinkFaults())
        self.tamper = tamper
        self.clock = clock or (lambda t: t)
        self.dt = 1.0 / self.cfg.daemon.tick_hz
        self.upstream: Callable[[float], bytes | None] | None = None
        self.sent_setpoints: list[tuple[float, Any]] = []
        self.last_record: TickRecord | None = None
        self._next_hb = 0.0
        self._last_flush = 0.0
        # A scenario's mission: uploaded and started by a ground station on the same bytes.
        self.gcs: MissionUpload | None = None
        self._gcs_parser = M.MAVLink(None)
        self._gcs_parser.robust_parsing = True
        if scenario.own.mission_ned_m:
            self.gcs = mission_upload(scenario, self.sim.geodetic)
            self.sim.receive(self.gcs.start())

    def _stamp_us(self) -> int:
        return self._epoch_us + round(self.sim.t_s * 1e6)

    def _raw(self, pkt: bytes) -> None:
        if self.log is not None:
            self.log.raw(self._stamp_us(), pkt)

    def _ground_station(self, pkt: bytes) -> None:
        """The mission's upload and start (until then, the simulator's packets are read)."""
        assert self.gcs is not None
        was_done = self.gcs.done
        for msg in self._gcs_parser.parse_buffer(pkt) or []:
            for out in self.gcs.handle(msg):
                self.sim.receive(out)
        if self.gcs.done and not was_done:
            if not self.gcs.accepted:
                raise VehicleCommandError("mission upload", f"MAV_MISSION_RESULT {self.gcs.result}")
            self.sim.receive(self.gcs.start_mission())
            self.gcs = None

    def step(self) -> None:
        f = self.faults(self.sim.t_s)
        for pkt in self.sim.step(self.dt):
            if self.gcs is not None:
                self._ground_station(pkt)
            if f.drop_to_companion:
                continue
            t_c = self.clock(self.sim.t_s)
            for got in self.tamper(self.sim.t_s, pkt) if self.tamper else [pkt]:
                self.core.handle_vehicle(got, t_c)
                self._raw(got)
        t_c = self.clock(self.sim.t_s)
        if self.upstream is not None:
            up = self.upstream(self.sim.t_s)
            if up is not None:
                self.core.handle_upstream(up, t_c)
        outp = self.core.tick(t_c)
        self.last_record = outp.record
        if self.sim.t_s >= self._next_hb:
            outp.packets.extend(self.core.housekeeping(t_c))
            self._next_hb += 1.0 / self.cfg.daemon.heartbeat_hz
        if self.log is not None and outp.record["commanding"]:  # kept with the logs only
            self.sent_setpoints.append((self.sim.t_s, outp.record))
        for pkt in outp.packets:
            if not f.drop_to_vehicle:
                self.sim.receive(pkt)
                self._raw(pkt)
        if self.log is not None:
            self.log.tick(self._stamp_us() * 1000, outp.record)
            if self.sim.t_s - self._last_flush >= 1.0:
                self.log.flush()
                self._last_flush = self.sim.t_s

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        for _ in range(math.ceil((duration_s or self.scenario.duration_s) / self.dt)):
            self.step()
        return self.finish()

    def finish(self) -> dict[str, Any]:
        """Shut the companion down, close logs; the summary (empty when not recording)."""
        for pkt in self.core.shutdown(self.sim.t_s):
            self.sim.receive(pkt)
        self.sim.close()
        if self.log is None:
            return {}
        self.log.meta(self._stamp_us() * 1000, self.core.counters() | {"tick_overruns": 0})
        self.log.close()
        return summarise(self.scenario, self.cfg, self.out, self.out / "companion.mcap")


def run_lockstep(scenario: Scenario, cfg: CompanionConfig, out: Path) -> dict[str, Any]:
    return Lockstep(scenario, cfg, out).run()


def mission_upload(
    scenario: Scenario, to_geodetic: Callable[[Any], tuple[float, float, float]]
) -> MissionUpload:
    """The ground station's upload of a scenario's mission (`[own] mission_ned_m`)."""
    return MissionUpload(
        scenario.own.mission_ned_m,
        lambda n, e, d: to_geodetic(np.array([n, e, d])),
        scenario.sim.home_alt_m,
        scenario.sim.autopilot,
    )


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_toml(cfg: CompanionConfig, path: Path) -> None:
    """Serialise a configuration (all sections) so `companion run --config` reads it back;
    secrets are left out (a password reaches `companion run` through `MQTT_PASSWORD_ENV`).
    TOML has no null: an unset optional key is left out (it reads back as None)."""
    doc = {
        section: {k: v for k, v in body.items() if v is not None and v != REDACTED}
        for section, body in redacted(cfg).items()
    }
    path.write_bytes(tomli_w.dumps(doc).encode())


def run_realtime(
    scenario: Scenario,
    scenario_path: Path,
    cfg: CompanionConfig,
    out: Path,
    *,
    sim_signing_key_file: str | None = None,
    attack: Callable[[tuple[str, int]], contextlib.AbstractContextManager[Any]] | None = None,
    via_mavproxy: bool = False,
) -> dict[str, Any]:
    """`sim-bridge` and `companion run` as two processes over UDP for the scenario's
    duration. The simulator signs with `sim_signing_key_file` (default: the companion's
    `link.signing_key_file`, if any). `attack(address)`: a context that runs while they fly,
    given the companion's vehicle-link address (hostile traffic from a second address).
    `via_mavproxy`: MAVProxy routes between them, as on a companion computer (the simulator
    sends only to MAVProxy's master port, MAVProxy forwards to the companion's and back)."""
    out.mkdir(parents=True, exist_ok=True)
    sim_key = cfg.link.signing_key_file if sim_signing_key_file is None else sim_signing_key_file
    vport, cport = free_udp_port(), free_udp_port()
    mport = free_udp_port() if via_mavproxy else cport  # where the simulator sends
    cfg = sitl_config(scenario, cfg, f"udpin:127.0.0.1:{cport}", out)
    cfg_path = out / "companion.toml"
    write_toml(cfg, cfg_path)
    env = os.environ | {"PYTHONUNBUFFERED": "1", MQTT_PASSWORD_ENV: cfg.mqtt.password}
    sim_log = (out / "sim.log").open("w")
    comp_log = (out / "companion.log").open("w")
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_bridge",
            "--scenario",
            str(scenario_path),
            "--bind",
            f"127.0.0.1:{vport}",
            "--target",
            f"127.0.0.1:{mport}",
            "--truth",
            str(out / "truth.csv"),
            "--config",
            str(cfg_path),
            "--duration",
            str(scenario.duration_s + 2.0),
            "--counters",
            str(out / "sim_counters.json"),
            "--autopilot",
            scenario.sim.autopilot,
            *(["--signing-key", sim_key] if sim_key else []),
        ],
        stdout=sim_log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    procs = [sim]
    if via_mavproxy:
        router_log = (out / "mavproxy.log").open("w")
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "MAVProxy.mavproxy",
                    f"--master=udpin:127.0.0.1:{mport}",
                    f"--out=udpout:127.0.0.1:{cport}",
                    "--daemon",
                    "--non-interactive",
                    "--no-state",
                    "--default-modules=",
                    # The companion asks the vehicle for its streams; MAVProxy's own
                    # requests (4 Hz by default) would slow them on ArduPilot.
                    "--streamrate=-1",
                ],
                stdin=subprocess.DEVNULL,
                stdout=router_log,
                stderr=subprocess.STDOUT,
                env=env,
            )
        )
        router_log.close()  # the child has its own descriptor
    comp = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "companion",
            "-v",
            "run",
            "--config",
            str(cfg_path),
            "--out",
            str(out),
        ],
        stdout=comp_log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    deadline = time.monotonic() + scenario.duration_s + 1.0  # before the simulator's end
    try:
        if scenario.own.mission_ned_m:  # a ground station uploads and starts it
            gcs = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{vport}", source_system=255, source_component=190
            )
            try:
                home = scenario.sim
                frame = LocalFrame(home.home_lat_deg, home.home_lon_deg, home.home_alt_m)
                upload_over(gcs, mission_upload(scenario, lambda p: frame.to_geodetic(*p)))
            finally:
                gcs.close()
        with attack(("127.0.0.1", cport)) if attack else contextlib.nullcontext():
            while time.monotonic() < deadline and sim.poll() is None and comp.poll() is None:
                time.sleep(0.1)
    finally:
        for proc in (comp, *procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in (comp, *procs):
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        sim_log.close()
        comp_log.close()
    logs = sorted(out.glob("companion-*.mcap"))
    return summarise(
        scenario,
        cfg,
        out,
        logs[-1] if logs else None,
        exit_codes={"sim_bridge": sim.returncode, "companion": comp.returncode},
    )


def summarise(
    scenario: Scenario,
    cfg: CompanionConfig,
    out: Path,
    log_path: Path | None,
    exit_codes: dict[str, int] | None = None,
) -> dict[str, Any]:
    truth_csv = read_truth(out / "truth.csv")
    t, truth = truth_csv.t_s, truth_csv.tracks
    own = truth["own"]
    r_min = cfg.barrier.r_h_m
    seps = {
        k: q_distance(own[:, :3] - v[:, :3], cfg.barrier) for k, v in truth.items() if k != "own"
    }
    sep_all = np.min(np.stack(list(seps.values())), axis=0) if seps else np.full(len(t), np.inf)
    goal = np.asarray(scenario.own.goal_ned_m)
    at_goal = np.flatnonzero(np.linalg.norm(own[:, :3] - goal, axis=1) < cfg.goal.arrive_radius_m)
    ticks: list[dict[str, Any]] = []
    final: dict[str, Any] = {}
    if log_path is not None and log_path.exists():
        for topic, rec in iter_log(log_path):
            if topic == "/companion/tick":
                ticks.append(rec)
            elif "ticks" in rec:
                final = rec
    compute = np.array([r.get("compute_us", 0.0) for r in ticks]) if ticks else np.zeros(1)
    jitter = np.array([abs(r.get("jitter_ms", 0.0)) for r in ticks]) if ticks else np.zeros(1)
    summary = {
        "scenario": scenario.name,
        "duration_s": float(t[-1]) if t.size else 0.0,
        "min_true_separation_m": float(np.min(sep_all)) if t.size else math.inf,
        "r_min_m": r_min,
        "violations": int(np.sum(sep_all < r_min)),
        "per_intruder_min_separation_m": {k: float(np.min(v)) for k, v in seps.items()},
        "reached_goal": bool(at_goal.size),
        "time_to_goal_s": float(t[at_goal[0]]) if at_goal.size else None,
        "ticks": len(ticks),
        "ticks_commanding": int(sum(r.get("commanding", False) for r in ticks)),
        "interventions_ticks": int(sum(r.get("action") not in ("pass", "none") for r in ticks)),
        "tick_overruns": int(final.get("tick_overruns", 0)),
        "tick_compute_p50_us": float(np.percentile(compute, 50)),
        "tick_compute_p99_us": float(np.percentile(compute, 99)),
        "tick_jitter_p99_ms": float(np.percentile(jitter, 99)),
        "qp_status_counts": dict(Counter(r.get("qp_status", "?") for r in ticks)),
        "actions": dict(Counter(r.get("action", "?") for r in ticks)),
        "counters": final,
        "logs": {
            "flight_log": str(log_path) if log_path else None,
            "truth": str(out / "truth.csv"),
            "tlog": str(log_path.with_suffix(".tlog")) if log_path else None,
        },
    }
    if exit_codes is not None:
        summary["exit_codes"] = exit_codes
    if (out / "sim_counters.json").exists():
        summary["sim_counters"] = json.loads((out / "sim_counters.json").read_text())
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2) + "\n")
    return summary


def run_record(scenario: Scenario, cfg: CompanionConfig, out: Path, log_path: Path) -> RunRecord:
    """A `RunRecord` (the offline loop's history type, which the figures read) from a SITL
    run's ground truth and flight log, sampled at the companion's ticks."""
    truth_csv = read_truth(out / "truth.csv")
    t_truth, truth = truth_csv.t_s, truth_csv.tracks
    ids = [s.id for s in scenario.intruders]
    ticks = [r for topic, r in iter_log(log_path) if topic == "/companion/tick"]
    ticks = [r for r in ticks if r.get("own_p_ned_m") is not None]
    rec = RunRecord(
        scenario.name, cfg.barrier.r_h_m, np.asarray(scenario.own.goal_ned_m, dtype=float), ids
    )
    t = np.array([r["t_s"] for r in ticks])
    k = np.clip(np.searchsorted(t_truth, t), 0, len(t_truth) - 1)
    rec.t_s = t
    rec.p_own_ned_m = truth["own"][k, :3]
    rec.v_own_ned_mps = truth["own"][k, 3:]
    nan3 = [math.nan] * 3
    rec.u_nom_ned_mps = np.array([r["u_nom_ned_mps"] or nan3 for r in ticks])
    rec.u_cmd_ned_mps = np.array([r["u_cmd_ned_mps"] or nan3 for r in ticks])
    rec.p_true_ned_m = (
        np.stack([truth[i][k, :3] for i in ids], axis=1) if ids else np.zeros((len(t), 0, 3))
    )
    n = len(ids)
    rec.p_est_ned_m = np.full((len(t), n, 3), np.nan)
    rec.bound_m = np.full((len(t), n), np.nan)
    rec.h = np.full((len(t), n), np.nan)
    # Match tracks to intruders by their identities (ADS-B, cooperative, Remote ID, UTM;
    # a merged track is named by one of them).
    key = {ident: j for j, s in enumerate(scenario.intruders) for ident in s.track_ids}
    for i, r in enumerate(ticks):
        for nb in r["neighbors"]:
            j = key.get(nb["id"])
            if j is not None:
                rec.p_est_ned_m[i, j] = nb["p_est_ned_m"]
                rec.bound_m[i, j] = nb["bound_m"]
                rec.h[i, j] = math.nan if nb["h"] is None else nb["h"]
    d = rec.p_own_ned_m[:, None, :] - rec.p_true_ned_m
    rec.separation_m = np.linalg.norm(d, axis=2)
    rec.protection_m = q_distance(d, cfg.barrier)
    rec.solve_time_us = np.array([r["solve_time_us"] for r in ticks])
    rec.actions = [r["action"] for r in ticks]
    rec.qp_statuses = [r["qp_status"] for r in ticks]
    at_goal = np.flatnonzero(
        np.linalg.norm(rec.p_own_ned_m - rec.goal_ned_m, axis=1) < cfg.goal.arrive_radius_m
    )
    rec.time_to_goal_s = float(t[at_goal[0]]) if at_goal.size else None
    return rec
