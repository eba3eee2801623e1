"""The daemon end to end: encounters, filter mode, faults, logs — truth from sim_bridge."""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from companion.config import CompanionConfig, load_config
from companion.core.barrier import barrier_rows
from companion.core.filter import SafetyFilter
from companion.link.ardupilot import GUID_TIMEOUT_S, CopterMode
from companion.link.px4 import Mode
from companion.logs.flightlog import iter_log, read_ticks
from companion.runtime import CompanionCore
from sim_bridge.scenario import load_scenario, parse_scenario, with_autopilot
from tests.conftest import ROOT, SCENARIOS, run_sitl_processes
from tools.sitl import LinkFaults, Lockstep, free_udp_port, run_realtime, write_toml

CFG = load_config(ROOT / "configs" / "companion.toml")
PAPER_CFG = load_config(ROOT / "configs" / "paper.toml")
ENCOUNTERS = ["head_on", "crossing", "overtaking", "converging3", "remote_id"]


def _cfg_for(name: str) -> tuple[Path, CompanionConfig]:
    if name == "paper":
        return ROOT / "configs" / "paper.toml", PAPER_CFG
    return ROOT / "configs" / "companion.toml", CFG


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
@pytest.mark.parametrize("name", [*ENCOUNTERS, "paper"])
def test_lockstep_encounters_keep_separation(name: str, autopilot: str, tmp_path: Path) -> None:
    _, cfg = _cfg_for(name)
    sc = with_autopilot(load_scenario(SCENARIOS / f"{name}.toml"), autopilot)
    run = Lockstep(sc, cfg, tmp_path)
    s = run.run()
    assert run.core.status is not None and run.core.status.ardupilot == (autopilot == "ardupilot")
    assert run.core.we_requested_offboard  # OFFBOARD on PX4, GUIDED on ArduPilot
    assert s["violations"] == 0, s
    assert s["min_true_separation_m"] >= s["r_min_m"]
    assert s["reached_goal"], s
    assert s["ticks_commanding"] > 0.9 * s["ticks"]
    assert s["interventions_ticks"] > 0  # the intruders were actually in the way


def test_the_rows_read_the_own_state_at_the_ticks_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The vehicle states its position at 30 Hz and the tick runs at 50 Hz, so the last
    state is up to 33 ms old when the rows read it, while the neighbors are estimated at
    the tick's time. The tick flies the state forward by the model under the setpoints
    sent since (`CompanionCore._own_now`): on head_on (the simulated lag is the modelled
    one), every commanding tick's h from the state the filter read is the h of the
    simulator's true state at that tick to 1 mm. Read as measured (before), the ticks
    between two states were certified up to 0.3 m off, in both directions, tick to tick.
    Before the vehicle follows (OFFBOARD), the state is flown at constant velocity; the
    record holds the state the filter read."""
    ls = Lockstep(load_scenario(SCENARIOS / "head_on.toml"), CFG, tmp_path, record=False)
    filt = ls.core.filter
    assert isinstance(filt, SafetyFilter)
    step = filt.step
    seen: list[tuple[Any, Any, Any, Any]] = []

    def spy(p: Any, v: Any, u: Any, est: Any, goal: Any = None) -> Any:
        res = step(p, v, u, est, goal)
        seen.append((np.array(p), np.array(v), est, res.h))
        return res

    monkeypatch.setattr(filt, "step", spy)
    worst = checked = 0.0
    unfollowed = 0
    for _ in range(round(30.0 / ls.dt)):
        seen.clear()
        ls.step()
        if not seen:
            continue
        p, v, est, h = seen[-1]
        rec, own = ls.last_record, ls.core.own
        assert rec is not None and own is not None
        assert rec["own_p_ned_m"] == p.tolist() and rec["own_v_ned_mps"] == v.tolist()
        if not (ls.core.commanding and ls.core.followed):  # not flying our setpoints yet
            age_s = ls.sim.t_s - own.t_s
            assert np.allclose(p, own.p_ned_m + own.v_ned_mps * age_s) and np.allclose(
                v, own.v_ned_mps
            )
            unfollowed += 1
            continue
        truth = ls.sim.vehicle.state
        rows = barrier_rows(truth.p_ned_m, truth.v_ned_mps, est, filt.cfg.barrier, filt.cfg.vehicle)
        ok = np.isfinite(h) & (np.abs(h) < 100.0)
        if ok.any():
            worst = max(worst, float(np.abs(rows.h[ok] - h[ok]).max()))
            checked += 1
    assert checked > 300  # ticks with the intruder within 100 m of h = 0
    assert unfollowed > 10  # before OFFBOARD: constant velocity
    assert worst <= 1e-3, worst


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_monitor_mode_alerts_but_never_commands(autopilot: str, tmp_path: Path) -> None:
    """`daemon.mode = "monitor"`: head_on's intruder flies through the hovering vehicle's
    position. The companion tracks and certifies it, sends COLLISION and a STATUSTEXT
    saying it would act, records the command it would have sent, and sends the vehicle no
    setpoint and no mode change (its .tlog, what went out; the vehicle stays in HOLD)."""
    cfg = dataclasses.replace(CFG, daemon=dataclasses.replace(CFG.daemon, mode="monitor"))
    sc = with_autopilot(load_scenario(SCENARIOS / "head_on.toml"), autopilot)
    ls = Lockstep(sc, cfg, tmp_path)
    for _ in range(round(45.0 / sc.dt_s)):
        ls.step()
    s = ls.finish()
    assert not ls.core.we_requested_offboard and s["ticks_commanding"] == 0
    assert s["counters"]["setpoints_sent"] == 0
    sent: dict[str, int] = {}
    conn = mavutil.mavlink_connection(str(tmp_path / "companion.tlog"), dialect="common")
    texts, commands = [], set()
    while (m := conn.recv_match()) is not None:
        if m.get_srcComponent() == CFG.link.own_compid:  # what the companion sent
            sent[m.get_type()] = sent.get(m.get_type(), 0) + 1
            if m.get_type() == "STATUSTEXT":
                texts.append(m.text)
            if m.get_type() == "COMMAND_LONG":  # stream and origin requests only
                commands.add(m.command)
    conn.close()
    assert "SET_POSITION_TARGET_LOCAL_NED" not in sent and "SET_MODE" not in sent, sent
    assert M.MAV_CMD_DO_SET_MODE not in commands, commands
    assert sent.get("COLLISION", 0) > 5, sent
    assert any(t.startswith("Avoidance would act") for t in texts), texts
    ticks = read_ticks(tmp_path / "companion.mcap")
    would = [r for r in ticks if r.get("action") in ("filter", "softened", "brake")]
    assert len(would) > 50  # it would have changed the vehicle's motion, and says how
    assert all(r["u_cmd_ned_mps"] is not None and not r["commanding"] for r in would)
    assert min(nb["h"] for r in would for nb in r["neighbors"] if nb["h"] is not None) < 0.0


@pytest.mark.slow
def test_remote_id_tracks_bound_their_true_error(tmp_path: Path) -> None:
    """Two drones heard only on Remote ID (the simulator's OPEN_DRONE_ID_LOCATION, time
    stamps against its UTC): each is one `rid:` track whose bound covers the true error of
    its estimate (the simulator's ground truth) on every tick, and both are avoided."""
    sc = load_scenario(SCENARIOS / "remote_id.toml")
    ls = Lockstep(sc, CFG, tmp_path)
    truth = {s.track_id: j for j, s in enumerate(sc.intruders)}
    checked = covered = 0
    seen: set[str] = set()
    for _ in range(round(sc.duration_s / sc.dt_s)):
        ls.step()
        assert ls.last_record is not None
        for nb in ls.last_record["neighbors"]:
            seen.add(nb["id"])
            j = truth[nb["id"]]  # no track but the two drones'
            err = math.dist(nb["p_est_ned_m"], ls.sim.neighbors[j].motion.p_ned_m.tolist())
            checked += 1
            covered += err <= nb["bound_m"]
    s = ls.finish()
    assert seen == {"rid:RID-CROSS-1", "rid:RID-HEAD-2"}
    assert checked > 2000 and covered == checked, (covered, checked)
    assert s["violations"] == 0 and s["reached_goal"], s
    assert s["counters"]["received"]["OPEN_DRONE_ID_LOCATION"] > 100


@pytest.mark.slow
def test_pressure_altitudes_are_bounded_vertically_only(tmp_path: Path) -> None:
    """pressure_altitude.toml: an ADS-B crosser whose QNH altitude reads 24 m high and a
    Remote ID drone whose standard-pressure altitude reads 60 m low, both truly at our
    altitude. On every tick the whole bound covers the 3-D error of the estimate and the
    bound less its vertical part (the configured 30 and 150 m) the horizontal error (the
    simulator's ground truth); both are avoided. Before, the offsets were taken as white
    noise: the Remote ID bound covered 35 % of ticks."""
    sc = load_scenario(SCENARIOS / "pressure_altitude.toml")
    ls = Lockstep(sc, CFG, tmp_path)
    truth = {s.track_id: j for j, s in enumerate(sc.intruders)}
    checked = covered = 0
    vertical: dict[str, set[float]] = {}
    for _ in range(round(sc.duration_s / sc.dt_s)):
        ls.step()
        assert ls.last_record is not None
        for nb in ls.last_record["neighbors"]:
            e = np.subtract(nb["p_est_ned_m"], ls.sim.neighbors[truth[nb["id"]]].motion.p_ned_m)
            b, b_v = nb["bound_m"], nb["bound_vertical_m"]
            vertical.setdefault(nb["id"], set()).add(b_v)
            checked += 1
            covered += float(np.linalg.norm(e)) <= b and float(np.hypot(*e[:2])) <= b - b_v
    s = ls.finish()
    assert vertical == {"icao:C20001": {30.0}, "rid:RID-BARO": {150.0}}
    assert checked > 7000 and covered == checked, (covered, checked)
    assert s["violations"] == 0 and s["reached_goal"], s
    assert s["min_true_separation_m"] >= s["r_min_m"]


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_one_aircraft_on_several_sources_is_one_track(tmp_path: Path, autopilot: str) -> None:
    """multi_source.toml: a drone on ADS-B and Remote ID, one on UTM and Remote ID (the same
    UAS ID in BASIC_ID), and two drones side by side 25 m apart on ADS-B and Remote ID.
    The first two become one track each, the pair never does, and every track's bound
    covers the true error of its estimate (the simulator's ground truth) on every tick."""
    sc = with_autopilot(load_scenario(SCENARIOS / "multi_source.toml"), autopilot)
    ls = Lockstep(sc, CFG, tmp_path)
    truth = {ident: j for j, s in enumerate(sc.intruders) for ident in s.track_ids}
    checked = covered = 0
    groups: dict[tuple[str, ...], float] = {}
    for _ in range(round(sc.duration_s / sc.dt_s)):
        ls.step()
        assert ls.last_record is not None
        for nb in ls.last_record["neighbors"]:
            heard = tuple(nb["heard_as"])
            groups.setdefault(heard, ls.last_record["t_s"])
            assert len({truth[i] for i in heard}) == 1, heard  # never two aircraft in one
            j = truth[nb["id"]]
            err = math.dist(nb["p_est_ned_m"], ls.sim.neighbors[j].motion.p_ned_m.tolist())
            checked += 1
            covered += err <= nb["bound_m"]
            if heard == ("rid:UTM-B", "utm:UTM-B"):
                assert nb["uas_id"] == "UTM-B"
    s = ls.finish()
    assert groups[("rid:UAV-A", "icao:A1B2C3")] < 30.0, groups
    assert groups[("rid:UTM-B", "utm:UTM-B")] < 8.0, groups  # declared: the minimum window
    assert checked > 10_000 and covered == checked, (covered, checked)
    assert s["violations"] == 0 and s["reached_goal"], s
    assert s["counters"]["received"]["UTM_GLOBAL_POSITION"] > 60
    assert not any(k.startswith("association undone") for k in s["counters"]["association"])


@pytest.mark.slow
def test_realtime_two_processes_over_udp(tmp_path: Path) -> None:
    """`companion sitl` (sim_bridge + companion run as OS processes, loopback UDP): three
    intruders at once, and Remote ID (its time stamps on both wall clocks), side by side.
    Every bundled scenario is flown in lockstep on the same bytes and assertions above; this
    is the process and socket path."""
    for name, s in run_sitl_processes(["converging3", "remote_id"], tmp_path).items():
        assert s["violations"] == 0, (name, s)
        assert s["reached_goal"], (name, s)
        assert s["ticks_commanding"] > 0.9 * s["ticks"]  # commanding almost throughout
        tlog = Path(s["logs"]["tlog"])
        conn = mavutil.mavlink_connection(str(tlog), dialect="common")
        kinds = set()
        while (m := conn.recv_match()) is not None:
            kinds.add(m.get_type())
        conn.close()
        traffic = "OPEN_DRONE_ID_LOCATION" if name == "remote_id" else "ADSB_VEHICLE"
        assert {
            "SET_POSITION_TARGET_LOCAL_NED",
            traffic,
            "LOCAL_POSITION_NED",
            "HEARTBEAT",
        } <= kinds


@pytest.mark.slow
def test_realtime_against_the_ardupilot_personality(tmp_path: Path) -> None:
    """Two OS processes over loopback UDP with sim_bridge as ArduCopter: the companion
    detects it from HEARTBEAT, asks for GUIDED (mode 4) and flies two bundled scenarios."""
    for name, s in run_sitl_processes(
        ["head_on", "crossing"], tmp_path, autopilot="ardupilot"
    ).items():
        assert s["violations"] == 0 and s["reached_goal"], (name, s)
        assert s["ticks_commanding"] > 0.9 * s["ticks"]
        conn = mavutil.mavlink_connection(s["logs"]["tlog"], dialect="common")
        modes, requests = set(), set()
        while (m := conn.recv_match()) is not None:
            if m.get_type() == "HEARTBEAT" and m.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA:
                modes.add(m.custom_mode)
            if m.get_type() == "COMMAND_LONG" and m.command == M.MAV_CMD_DO_SET_MODE:
                requests.add(int(m.param2))
        conn.close()
        assert CopterMode.GUIDED in modes, modes
        # GUIDED to fly, LOITER on exit (hold_on_exit), nothing else
        assert CopterMode.GUIDED in requests, requests
        assert requests <= {CopterMode.GUIDED, CopterMode.LOITER}, requests


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_mavproxy_routes_between_the_vehicle_and_the_companion(
    autopilot: str, tmp_path: Path
) -> None:
    """A real router in the loop, as on a companion computer: sim_bridge sends only to
    MAVProxy's master port, MAVProxy forwards to the companion's port and back; the
    companion flies head_on through it, against either autopilot personality."""
    sc = with_autopilot(load_scenario(SCENARIOS / "head_on.toml"), autopilot)
    s = run_realtime(sc, SCENARIOS / "head_on.toml", CFG, tmp_path, via_mavproxy=True)
    assert s["exit_codes"] == {"sim_bridge": 0, "companion": 0}, s
    assert s["violations"] == 0 and s["reached_goal"], s
    assert s["ticks_commanding"] > 0.9 * s["ticks"]
    assert s["sim_counters"]["setpoints"] > 0.9 * s["ticks"]  # our setpoints, routed back
    assert s["counters"]["received"]["ADSB_VEHICLE"] > 30  # the traffic, routed to us


def _straight_upstream(v: tuple[float, float, float]) -> object:
    enc = M.MAVLink(None, srcSystem=2, srcComponent=1)

    def send(t: float) -> bytes:
        msg = enc.set_position_target_local_ned_encode(
            int(t * 1000),
            1,
            191,
            M.MAV_FRAME_LOCAL_NED,
            0b0000_1101_1100_0111,
            0,
            0,
            0,
            *v,
            0,
            0,
            0,
            0,
            0,
        )
        return bytes(msg.pack(enc))

    return send


def _filter_cfg() -> CompanionConfig:
    return dataclasses.replace(CFG, daemon=dataclasses.replace(CFG.daemon, mode="filter"))


def test_filter_mode_passes_input_unchanged_without_traffic(tmp_path: Path) -> None:
    sc = parse_scenario(
        {
            "name": "empty",
            "duration_s": 10.0,
            "own": {"start_ned_m": [0, 0, -50], "goal_ned_m": [100, 0, -50]},
        }
    )
    run = Lockstep(sc, _filter_cfg(), tmp_path)
    run.cfg = dataclasses.replace(
        run.cfg, daemon=dataclasses.replace(run.cfg.daemon, mode="filter")
    )
    run.core.cfg = run.cfg
    run.upstream = _straight_upstream((6.0, 1.0, 0.0))  # type: ignore[assignment]
    run.run()
    sent = [r for _, r in run.sent_setpoints]
    assert len(sent) > 400
    assert all(r["u_cmd_ned_mps"] == [6.0, 1.0, 0.0] for r in sent)
    assert all(r["action"] == "pass" for r in sent)


def test_filter_mode_shields_a_straight_path_through_an_intruder(tmp_path: Path) -> None:
    sc = load_scenario(SCENARIOS / "head_on.toml")
    run = Lockstep(sc, _filter_cfg(), tmp_path)
    run.cfg = dataclasses.replace(
        run.cfg, daemon=dataclasses.replace(run.cfg.daemon, mode="filter")
    )
    run.core.cfg = run.cfg
    run.upstream = _straight_upstream((8.0, 0.0, 0.0))  # type: ignore[assignment]
    s = run.run(45.0)
    assert s["violations"] == 0 and s["min_true_separation_m"] >= 10.0
    sent = [r for _, r in run.sent_setpoints]
    changed = [r for r in sent if r["action"] != "pass"]
    assert 0 < len(changed) < 0.5 * len(sent)  # minimally invasive: most of the time untouched
    passed = [r for r in sent if r["action"] == "pass"]
    assert all(r["u_cmd_ned_mps"] == [8.0, 0.0, 0.0] for r in passed)


def test_own_state_loss_stops_commanding_and_px4_failsafe_fires(tmp_path: Path) -> None:
    sc = load_scenario(SCENARIOS / "head_on.toml")
    run = Lockstep(
        sc, CFG, tmp_path, faults=lambda t: LinkFaults(drop_to_companion=10.0 <= t < 14.0)
    )
    mode_at: dict[float, Mode] = {}
    setpoints_at: dict[float, int] = {}
    for _ in range(round(25.0 / run.dt)):
        run.step()
        t = round(run.sim.t_s, 2)
        mode_at[t] = run.sim.mode
        setpoints_at[t] = run.sim.counters.setpoints
    s = run.finish()
    assert mode_at[9.9] is Mode.OFFBOARD
    # within own_state_timeout (0.5 s) the companion stops; PX4's 1 s offboard loss → HOLD
    assert setpoints_at[13.0] == setpoints_at[11.0]
    assert mode_at[12.0] is Mode.HOLD
    # link back: commanding resumes, offboard is requested again after 1 s of streaming
    assert setpoints_at[20.0] > setpoints_at[14.5]
    assert mode_at[20.0] is Mode.OFFBOARD
    ticks = read_ticks(tmp_path / "companion.mcap")
    assert any(r["not_ready"] == "own state lost" for r in ticks)
    assert s["violations"] == 0


@pytest.mark.slow
def test_link_loss_both_ways_and_return(tmp_path: Path) -> None:
    sc = load_scenario(SCENARIOS / "crossing.toml")
    down = lambda t: LinkFaults(drop_to_companion=5.0 <= t < 8.0, drop_to_vehicle=5.0 <= t < 8.0)  # noqa: E731
    run = Lockstep(sc, CFG, tmp_path, faults=down)
    s = run.run()
    assert s["violations"] == 0 and s["reached_goal"]
    assert run.sim.counters.offboard_losses == 1


@pytest.mark.slow
def test_neighbor_silent_then_back(tmp_path: Path) -> None:
    sc = load_scenario(SCENARIOS / "head_on.toml")
    run = Lockstep(sc, CFG, tmp_path)
    gen = run.sim.neighbors[0].sources[0][1]
    real_poll = gen.poll
    gen.poll = lambda t, p, v: [] if 8.0 <= t < 14.0 else real_poll(t, p, v)  # type: ignore[method-assign,assignment]
    s = run.run()
    ticks = read_ticks(tmp_path / "companion.mcap")
    bounds = {round(r["t_s"], 1): r["neighbors"][0]["bound_m"] for r in ticks if r["neighbors"]}
    assert bounds[13.9] > 3 * bounds[7.9]  # staleness widens the bound while silent
    assert bounds[16.0] < bounds[13.9]  # and it shrinks once reports are back
    assert s["violations"] == 0


def test_boxed_in_qp_infeasible_falls_back_and_logs(tmp_path: Path) -> None:
    ring = [
        {
            "id": f"R{i}",
            "icao": 0xD00000 + i,
            "motion": {
                "kind": "straight",
                "p0_ned_m": [100 * math.cos(a), 100 * math.sin(a), -50.0],
                "v_ned_mps": [-12 * math.cos(a), -12 * math.sin(a), 0.0],
            },
            "report": {"rate_hz": 2.0},
        }
        for i, a in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False))
    ]
    sc = parse_scenario(
        {
            "name": "boxed",
            "duration_s": 12.0,
            "own": {"start_ned_m": [0, 0, -50], "goal_ned_m": [300, 0, -50]},
            "intruder": ring,
        }
    )
    run = Lockstep(sc, CFG, tmp_path)
    run.run()
    ticks = read_ticks(tmp_path / "companion.mcap")
    actions = {r["action"] for r in ticks}
    assert actions & {"softened", "brake"}
    soft = [r for r in ticks if r["action"] == "softened"]
    assert all(r["qp_status"] != "solved" for r in soft)
    assert all(
        all(math.isfinite(x) for x in r["u_cmd_ned_mps"]) for r in ticks if r["u_cmd_ned_mps"]
    )
    assert any("softened" in r["reason"] for r in soft)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_dead_control_tick_stops_the_vehicle_on_both_autopilots(
    autopilot: str, tmp_path: Path
) -> None:
    """The companion's stop rule: when its tick dies, nothing re-sends a setpoint, so the
    vehicle flies its last command for the autopilot's timeout (PX4: offboard_loss_timeout_s,
    COM_OF_LOSS_T; ArduCopter: GUID_TIMEOUT) and then brakes. By the simulator's truth: its
    speed stays above 0.9 × the smaller of v0 and the last command's until the timeout, it
    never gets farther from where the tick died than v (timeout + τ) + v²/(2 a_max) + 2 m
    (v the larger of the two),
    and it is at rest (< 0.3 m/s) within the timeout + 6 s. PX4 then holds in HOLD,
    ArduPilot in GUIDED."""
    sc = with_autopilot(load_scenario(SCENARIOS / "head_on.toml"), autopilot)
    timeout_s = sc.sim.offboard_loss_timeout_s if autopilot == "px4" else GUID_TIMEOUT_S
    run = Lockstep(sc, CFG, tmp_path, record=False)
    for _ in range(round(8.0 / run.dt)):
        run.step()
    assert _mode(run) is Mode.OFFBOARD
    st = run.sim.vehicle.state
    v0, p0 = float(np.linalg.norm(st.v_ned_mps)), st.p_ned_m.copy()
    assert v0 > 5.0
    last = run.last_record
    assert last is not None and last["u_cmd_ned_mps"] is not None
    u_last = float(np.linalg.norm(last["u_cmd_ned_mps"]))  # avoiding: it may differ from v0
    died = run.sim.t_s
    veh = CFG.vehicle
    top = max(v0, u_last)
    reach_m = top * (timeout_s + veh.tau_s) + top**2 / (2 * veh.accel_hor_max_mps2) + 2.0
    rows: list[tuple[float, float, float]] = []
    while run.sim.t_s < died + timeout_s + 8.0:  # the simulator flies on; no tick, no setpoint
        run.sim.step(run.dt)
        d = float(np.linalg.norm(run.sim.vehicle.state.p_ned_m - p0))
        rows.append((run.sim.t_s - died, float(np.linalg.norm(run.sim.vehicle.state.v_ned_mps)), d))
    # flying the last command first (towards its speed, not braking)
    assert min(v for t, v, _ in rows if t < timeout_s - 0.1) > 0.9 * min(v0, u_last)
    assert max(d for _, _, d in rows) <= reach_m
    assert all(v < 0.3 for t, v, _ in rows if t > timeout_s + 6.0)
    assert _mode(run) is (Mode.HOLD if autopilot == "px4" else Mode.OFFBOARD)


def _mode(run: Lockstep) -> Mode:
    return run.sim.mode


def test_shutdown_leaves_vehicle_in_hold(tmp_path: Path) -> None:
    run = Lockstep(load_scenario(SCENARIOS / "head_on.toml"), CFG, tmp_path)
    for _ in range(round(5.0 / run.dt)):
        run.step()
    assert _mode(run) is Mode.OFFBOARD
    run.finish()
    assert _mode(run) is Mode.HOLD
    assert run.sim.setpoint is not None
    kind, vec = run.sim.setpoint
    assert kind == "velocity" and np.array_equal(vec, np.zeros(3))


def _start(cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("w") as fh:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(
            cmd, stdout=fh, stderr=subprocess.STDOUT, env=os.environ | {"PYTHONUNBUFFERED": "1"}
        )


@pytest.mark.slow
def test_sim_killed_then_companion_killed_minus_9(tmp_path: Path) -> None:
    vport, cport = free_udp_port(), free_udp_port()
    cfg_path = tmp_path / "c.toml"
    sc = load_scenario(SCENARIOS / "head_on.toml")
    from tools.sitl import sitl_config

    write_toml(sitl_config(sc, CFG, f"udpin:127.0.0.1:{cport}", tmp_path), cfg_path)
    sim = _start(
        [
            sys.executable,
            "-m",
            "sim_bridge",
            "--scenario",
            str(SCENARIOS / "head_on.toml"),
            "--bind",
            f"127.0.0.1:{vport}",
            "--target",
            f"127.0.0.1:{cport}",
        ],
        tmp_path / "sim.log",
    )
    comp = _start(
        [
            sys.executable,
            "-m",
            "companion",
            "-v",
            "run",
            "--config",
            str(cfg_path),
            "--out",
            str(tmp_path),
        ],
        tmp_path / "comp.log",
    )
    try:
        time.sleep(6.0)
        sim.kill()
        sim.wait(5)
        time.sleep(3.0)
        assert comp.poll() is None  # the companion survives its autopilot vanishing
        kill_unix_us = time.time_ns() // 1000
        comp.send_signal(signal.SIGKILL)
        comp.wait(5)
    finally:
        for p in (sim, comp):
            if p.poll() is None:
                p.kill()
                p.wait(5)
    log = next(tmp_path.glob("companion-*.mcap"))
    ticks = read_ticks(log)  # a log cut by kill -9 reads up to its last whole record
    assert len(ticks) > 300
    meta = next(iter(iter_log(log)))[1]
    kill_t = (kill_unix_us - meta["clock_unix0_us"]) * 1e-6  # the kill on the companion's clock
    assert ticks[-1]["t_s"] > kill_t - 1.0  # at most a second lost
    assert any(r["commanding"] for r in ticks)
    assert any(r["not_ready"] == "own state lost" for r in ticks)
    assert not ticks[-1]["commanding"]
    assert next(iter(iter_log(log)))[0] == "/companion/meta"


@pytest.mark.slow
def test_daemon_over_in_memory_transport(tmp_path: Path) -> None:
    """The asyncio Daemon (named tasks, tick loop, log writer) on the in-memory seam, with
    sim_bridge stepped in real time on the other end; COLLISION and STATUSTEXT go out."""
    import asyncio

    from companion.daemon import Daemon
    from companion.link.transport import MemoryTransport
    from sim_bridge.core import SimBridge
    from tools.sitl import sitl_config

    sc = load_scenario(SCENARIOS / "head_on.toml")
    cfg = sitl_config(sc, CFG, "memory", tmp_path)
    sim = SimBridge(sc, cfg.vehicle)
    ours, theirs = MemoryTransport.pair()
    seen: list[str] = []

    async def fly() -> Daemon:
        async with Daemon(cfg, tmp_path, vehicle=ours) as daemon:
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            parser = M.MAVLink(None)
            while loop.time() - t0 < 22.0:
                await asyncio.sleep(0.01)
                while not theirs.queue.empty():
                    pkt, _ = theirs.queue.get_nowait()
                    sim.receive(pkt)
                    seen.extend(m.get_type() for m in parser.parse_buffer(pkt) or [])
                for pkt in sim.step(0.01):
                    theirs.send(pkt)
            names = {t.get_name() for t in daemon._tasks}
            assert {"receive-vehicle", "heartbeat", "control-tick", "status"} <= names
            assert daemon.log is not None and daemon.log._thread.name == "log-writer"
        return daemon

    daemon = asyncio.run(fly())
    assert sim.mode is Mode.OFFBOARD or sim.mode is Mode.HOLD
    assert daemon.core.setpoints_sent > 800
    assert seen.count("HEARTBEAT") >= 15
    assert "COLLISION" in seen and "STATUSTEXT" in seen
    ticks = read_ticks(daemon.log.mcap_path) if daemon.log else []
    assert len(ticks) > 200 and sum(r["commanding"] for r in ticks) > 0.8 * len(ticks)
    assert any(r["action"] == "filter" for r in ticks)


def test_an_ardupilot_vehicle_other_than_a_copter_is_not_commanded() -> None:
    """ArduPlane and Rover number their modes differently (their 4 is not GUIDED): beside
    them the companion sends no setpoint and says why; beside ArduCopter it commands."""
    from tools.fuzz import Harness

    h = Harness(CFG, 7)
    armed = M.MAV_MODE_FLAG_SAFETY_ARMED | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for vehicle_type, commanding in ((M.MAV_TYPE_FIXED_WING, False), (M.MAV_TYPE_QUADROTOR, True)):
        hb = h.vehicle.heartbeat_encode(
            vehicle_type, M.MAV_AUTOPILOT_ARDUPILOTMEGA, armed, CopterMode.GUIDED, 4
        )
        h.core.handle_vehicle(bytes(hb.pack(h.vehicle)), h.t)
        out = h.core.tick(h.t + 0.02)
        assert h.core.commanding is commanding
        assert (out.record["u_cmd_ned_mps"] is not None) is commanding
        if not commanding:
            assert h.core.not_ready_reason.startswith("ArduPilot vehicle type 1")


def test_housekeeping_asks_ardupilot_for_its_streams_and_any_vehicle_for_its_origin() -> None:
    """ArduCopter streams nothing until asked: once its HEARTBEAT is seen, the companion
    requests the stream groups and message rates it reads, and asks again when the own state
    stops (a rebooted autopilot); without an origin it requests GPS_GLOBAL_ORIGIN and
    HOME_POSITION; PX4 gets no stream requests."""

    def sent(core: CompanionCore, t: float) -> list[tuple[str, object]]:
        rx = M.MAVLink(None)
        out: list[tuple[str, object]] = []
        for pkt in core.housekeeping(t):
            [msg] = rx.parse_buffer(pkt)
            kind = msg.get_type()
            key: object = 0
            if kind == "REQUEST_DATA_STREAM":
                key = msg.req_stream_id
            elif kind == "COMMAND_LONG":
                key = (msg.command, int(msg.param1))
            out.append((kind, key))
        return out

    ap = M.MAVLink(None, srcSystem=1, srcComponent=1)
    for autopilot, streams in ((M.MAV_AUTOPILOT_ARDUPILOTMEGA, True), (M.MAV_AUTOPILOT_PX4, False)):
        core = CompanionCore(CFG)
        first = sent(core, 0.0)
        origin = [
            ("COMMAND_LONG", (M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)),
            ("COMMAND_LONG", (M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)),
        ]
        assert first == [("HEARTBEAT", 0), *origin]
        hb = ap.heartbeat_encode(M.MAV_TYPE_QUADROTOR, autopilot, 0, 0, M.MAV_STATE_ACTIVE)
        org = ap.gps_global_origin_encode(473977420, 85455940, 488000, 0)
        core.handle_vehicle(bytes(hb.pack(ap)) + bytes(org.pack(ap)), 0.5)
        asked = [
            ("REQUEST_DATA_STREAM", M.MAV_DATA_STREAM_POSITION),
            ("REQUEST_DATA_STREAM", M.MAV_DATA_STREAM_EXTENDED_STATUS),
            ("REQUEST_DATA_STREAM", M.MAV_DATA_STREAM_EXTRA3),
            ("COMMAND_LONG", (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ADSB_VEHICLE)),
            ("COMMAND_LONG", (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)),
        ]
        assert sent(core, 1.0) == [("HEARTBEAT", 0), *(asked if streams else [])]
        pos = ap.local_position_ned_encode(0, 0.0, 0.0, -50.0, 0.0, 0.0, 0.0)
        core.handle_vehicle(bytes(pos.pack(ap)), 1.9)
        assert sent(core, 2.0) == [("HEARTBEAT", 0)]  # streams flowing: asked once only
        assert sent(core, 5.0) == [("HEARTBEAT", 0), *(asked if streams else [])]  # stopped


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_pilots_mode_change_wins_at_once(autopilot: str, tmp_path: Path) -> None:
    """Issue 32: the vehicle follows us (OFFBOARD / GUIDED), then a ground station puts it in
    HOLD / LOITER. From the next HEARTBEAT the companion sends no setpoint and asks for no
    mode, says why, and the vehicle stays in the pilot's mode; on ArduPilot, GUIDED
    selected again gives it back (PX4 refuses OFFBOARD without a setpoint stream: restart)."""
    sc = with_autopilot(load_scenario(SCENARIOS / "head_on.toml"), autopilot)
    ls = Lockstep(sc, CFG, tmp_path)
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)

    def set_mode(main: int, sub: int = 0) -> None:
        msg = gcs.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, main, sub, 0, 0, 0, 0)
        ls.sim.receive(msg.pack(gcs))

    def fly(seconds: float) -> None:
        for _ in range(round(seconds / sc.dt_s)):
            ls.step()

    fly(6.0)
    assert ls.core.commanding and ls.core.status is not None and ls.core.status.offboard
    hold = (int(CopterMode.LOITER), 0) if autopilot == "ardupilot" else Mode.HOLD.value
    set_mode(*hold)
    fly(1.5)  # a HEARTBEAT or two
    sent, requests = ls.core.setpoints_sent, ls.core.offboard_requested_s
    fly(8.0)
    assert not ls.core.commanding and ls.core.not_ready_reason.startswith("pilot took over")
    assert ls.core.setpoints_sent == sent and ls.core.offboard_requested_s == requests
    assert ls.sim.mode.name == "HOLD"  # the simulator's name for HOLD and LOITER
    if autopilot == "ardupilot":
        set_mode(int(CopterMode.GUIDED))
        fly(2.0)
        assert ls.core.commanding and ls.core.setpoints_sent > sent
    s = ls.finish()
    assert s["violations"] == 0


def test_the_operator_hears_each_change_once(caplog: pytest.LogCaptureFixture) -> None:
    """Issue 32: a silent vehicle is said at 5 s and every 30 s after (not a tick count at
    exit), then which autopilot answered, the origin, arming and mode, the mode asked for,
    the first report of each source, new and lost tracks with their range, a vehicle that
    ignores our setpoints, and why the companion cannot command yet: each once."""
    from types import SimpleNamespace

    from companion.daemon import _LinkWatch
    from companion.link.codec import VehicleStatus

    watch = _LinkWatch("udpout:10.0.0.9:14550", logging.getLogger("companion.test"), 1)
    tracks: list[tuple[list[str], list[float]]] = [([], [])]
    core = SimpleNamespace(
        status=None, placement=SimpleNamespace(frame=None), ticks=10,
        not_ready_reason="no own state",
        bank=SimpleNamespace(source_of=lambda i: "adsb" if i.startswith("icao") else "remote_id"),
        last_tracks=lambda: tracks[0], offboard_requested_s=-math.inf, commanding=False,
        takeover=None,
    )  # fmt: skip
    hold, offboard = Mode.HOLD.custom_mode, Mode.OFFBOARD.custom_mode
    with caplog.at_level(logging.INFO, logger="companion.test"):
        for t in (1.0, 6.0, 7.0, 20.0, 36.0, 37.0):
            watch.check(core, t)  # type: ignore[arg-type]
        core.status = VehicleStatus(37.5, armed=False, custom_mode=hold)
        core.placement.frame, core.not_ready_reason = object(), "disarmed"
        watch.check(core, 38.0)  # type: ignore[arg-type]
        core.status = VehicleStatus(38.5, armed=True, custom_mode=hold)
        core.not_ready_reason = ""
        tracks[0] = (["icao:C0FFEE", "rid:DRONE1"], [812.4, 95.0])
        core.commanding, core.offboard_requested_s = True, 38.9
        watch.check(core, 39.0)  # type: ignore[arg-type]
        for t in (40.0, 41.0, 42.0, 43.0):  # commanding; the vehicle stays in HOLD
            core.status = VehicleStatus(t - 0.2, armed=True, custom_mode=hold)
            watch.check(core, t)  # type: ignore[arg-type]
        core.status = VehicleStatus(43.8, armed=True, custom_mode=offboard)
        tracks[0] = (["icao:C0FFEE"], [640.0])
        watch.check(core, 44.0)  # type: ignore[arg-type]
    lines = [r.getMessage() for r in caplog.records]
    silent = "no HEARTBEAT from the vehicle at udpout:10.0.0.9:14550 after {} s: check link.vehicle"
    assert lines == [
        "not ready: no own state",
        silent.format(6),
        silent.format(36),
        "vehicle found at udpout:10.0.0.9:14550: PX4, system 1, MAV_TYPE 2",
        "vehicle disarmed",
        "vehicle mode: HOLD",
        "NED origin received",
        "not ready: disarmed",
        "vehicle armed",
        "asked the vehicle for OFFBOARD",
        "traffic: first adsb report (icao:C0FFEE)",
        "track icao:C0FFEE (adsb) at 812 m",
        "traffic: first remote_id report (rid:DRONE1)",
        "track rid:DRONE1 (remote_id) at 95 m",
        "ready",
        "commanding, but the vehicle stays in HOLD and ignores the setpoints: select OFFBOARD "
        "(or set daemon.request_offboard = true)",
        "vehicle mode: OFFBOARD",
        "track rid:DRONE1 lost (last at 95 m)",
    ], lines


@pytest.mark.slow
def test_run_exits_non_zero_without_a_vehicle_and_130_on_sigint(tmp_path: Path) -> None:
    """`companion run` towards a port nothing answers on: warned within 5 s, exit 1 at the
    end of --duration; interrupted (SIGINT), exit 130 as a shell reports it."""

    def run(name: str, *extra: str) -> subprocess.Popen[str]:
        cfg = dataclasses.replace(
            CFG,
            link=dataclasses.replace(CFG.link, vehicle=f"udpin:127.0.0.1:{free_udp_port()}"),
            daemon=dataclasses.replace(CFG.daemon, log_dir=str(tmp_path / name)),
        )
        write_toml(cfg, tmp_path / f"{name}.toml")
        cmd = [sys.executable, "-m", "companion", "run", "--config", str(tmp_path / f"{name}.toml")]
        return subprocess.Popen([*cmd, *extra], stderr=subprocess.PIPE, text=True)

    timed, stopped = run("timed", "--duration", "6.5"), run("stopped")
    time.sleep(3.0)
    stopped.send_signal(signal.SIGINT)
    _, err_stopped = stopped.communicate(timeout=20)
    _, err_timed = timed.communicate(timeout=20)
    assert stopped.returncode == 130, err_stopped
    assert timed.returncode == 1, err_timed
    assert "no HEARTBEAT from the vehicle" in err_timed and "after 5 s" in err_timed
    assert "no vehicle ever answered" in err_timed


def test_a_track_that_outruns_its_sources_speed_bound_is_named_and_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The flight configuration states 13 m/s for ADS-B UAVs; a UAV reported 100 m further
    on after 1 s shows that wrong for it: the operator is told which track, the counters
    say how many, and its track drops the reachable ball (tests/test_observer.py)."""
    core = CompanionCore(CFG)
    ap = M.MAVLink(None, srcSystem=1, srcComponent=1)
    org = ap.gps_global_origin_encode(473977420, 85455940, 488000, 0)
    core.handle_vehicle(bytes(org.pack(ap)), 0.0)
    flags = M.ADSB_FLAGS_VALID_COORDS | M.ADSB_FLAGS_VALID_ALTITUDE
    for k, lat_e7 in enumerate((473987420, 473996420)):  # 111 m, then 100 m north
        msg = ap.adsb_vehicle_encode(
            0xABCDEF, lat_e7, 85455940, 1, 538000, 0, 0, 0, b"FAST\0\0\0\0\0",
            M.ADSB_EMITTER_TYPE_UAV, 0, flags, 0,
        )  # fmt: skip
        with caplog.at_level(logging.WARNING, logger="companion.runtime"):
            core.handle_vehicle(bytes(msg.pack(ap)), 1.0 + k)
    assert core.counters()["reports_used"] == 2
    assert core.counters()["speed_bound_exceeded"] == 1
    [warning] = [r.getMessage() for r in caplog.records if "faster" in r.getMessage()]
    assert "icao:ABCDEF" in warning and "13 m/s" in warning and "adsb" in warning
