"""Beside a real mission (issue 32): the simulator flies missions uploaded with the MAVLink
mission protocol, and shield mode takes over from the autopilot's mission only for a
conflict, hands it back once clear, and yields at once to a pilot's mode change."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil, mavwp
from pymavlink.dialects.v20 import common as M

from companion.config import load_config
from companion.geodesy import LocalFrame
from companion.link.ardupilot import CopterMode
from companion.link.px4 import Mode
from companion.logs.flightlog import read_ticks
from sim_bridge.scenario import Scenario, load_scenario, with_autopilot
from tests.conftest import ROOT, SCENARIOS, SimProcess
from tools.gcs import await_vehicle
from tools.sitl import Lockstep, run_realtime

CFG = load_config(ROOT / "configs" / "companion.toml")
MISSION = SCENARIOS / "mission.toml"


def _mission(autopilot: str, traffic: bool = True) -> Scenario:
    sc = with_autopilot(load_scenario(MISSION), autopilot)
    return sc if traffic else dataclasses.replace(sc, intruders=())


def _await(conn: mavutil.mavfile, kinds: list[str], timeout_s: float = 5.0) -> Any:
    msg = conn.recv_match(type=kinds, blocking=True, timeout=timeout_s)
    assert msg is not None, f"no {kinds} within {timeout_s} s"
    return msg


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_pymavlinks_mission_tools_upload_a_mission_the_simulator_flies(
    autopilot: str, tmp_path: Path
) -> None:
    """Real UDP to a sim-bridge process: pymavlink's MAVWPLoader items (MISSION_ITEM, the
    way MAVProxy's wp module uploads them) go up item by item as the vehicle asks; the
    mission reads back with MISSION_REQUEST_INT; MAV_CMD_MISSION_START flies it in
    AUTO.MISSION / AUTO, each waypoint reached in order; CLEAR_ALL empties it."""
    sim = SimProcess(MISSION, tmp_path, ["--autopilot", autopilot, "--duration", "40"])
    conn = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{sim.vehicle_port}", source_system=255, source_component=190
    )
    try:
        await_vehicle(conn)
        sc = load_scenario(MISSION).sim
        frame = LocalFrame(sc.home_lat_deg, sc.home_lon_deg, sc.home_alt_m)
        points = [(12.0, 0.0, -40.0), (12.0, 12.0, -40.0)]
        if autopilot == "ardupilot":
            points = [(0.0, 0.0, 0.0), *points]  # item 0: home
        loader = mavwp.MAVWPLoader(target_system=1, target_component=1)
        for seq, (n, e, d) in enumerate(points):
            lat, lon, alt = frame.to_geodetic(n, e, d)
            loader.add(
                M.MAVLink_mission_item_message(
                    1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT,
                    0, 1, 0, 0, 0, 0, lat, lon, alt - sc.home_alt_m,
                )
            )  # fmt: skip
        conn.waypoint_count_send(loader.count())
        while msg := _await(conn, ["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"]):
            if msg.get_type() == "MISSION_ACK":
                assert msg.type == M.MAV_MISSION_ACCEPTED
                break
            conn.mav.send(loader.wp(msg.seq))
        conn.waypoint_request_list_send()
        count = _await(conn, ["MISSION_COUNT"]).count
        assert count == len(points)
        for seq in range(count):
            conn.mav.mission_request_int_send(1, 1, seq, M.MAV_MISSION_TYPE_MISSION)
            item = _await(conn, ["MISSION_ITEM_INT"])
            assert item.seq == seq and item.command == M.MAV_CMD_NAV_WAYPOINT
            sent = float(np.float32(loader.wp(seq).x))  # what MISSION_ITEM's float carried
            assert abs(item.x - round(sent * 1e7)) <= 1
        conn.mav.mission_ack_send(1, 1, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)
        conn.mav.command_long_send(1, 1, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
        ack = _await(conn, ["COMMAND_ACK"])
        assert ack.command == M.MAV_CMD_MISSION_START and ack.result == M.MAV_RESULT_ACCEPTED
        first = 1 if autopilot == "ardupilot" else 0
        reached: list[int] = []
        auto_seen = False
        deadline = time.monotonic() + 20.0
        while len(reached) < len(points) - first and time.monotonic() < deadline:
            msg = conn.recv_match(type=["MISSION_ITEM_REACHED", "HEARTBEAT"], blocking=True,
                                  timeout=1.0)  # fmt: skip
            if msg is None:
                continue
            if msg.get_type() == "MISSION_ITEM_REACHED":
                reached.append(msg.seq)
            elif msg.get_srcSystem() == 1:
                auto = (
                    msg.custom_mode == CopterMode.AUTO
                    if autopilot == "ardupilot"
                    else msg.custom_mode == Mode.MISSION.custom_mode
                )
                auto_seen = auto_seen or auto
        assert reached == list(range(first, len(points))), reached
        assert auto_seen
        conn.mav.mission_clear_all_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
        assert _await(conn, ["MISSION_ACK"]).type == M.MAV_MISSION_ACCEPTED
        conn.waypoint_request_list_send()
        assert _await(conn, ["MISSION_COUNT"]).count == 0
    finally:
        conn.close()
        sim.stop()


def _fly(ls: Lockstep, seconds: float) -> list[str]:
    """Step the lockstep run; the simulator's mode after each step."""
    modes = []
    for _ in range(round(seconds / ls.dt)):
        ls.step()
        modes.append(ls.sim.mode.name)
    return modes


def _runs(modes: list[str]) -> list[str]:
    return [m for i, m in enumerate(modes) if i == 0 or modes[i - 1] != m]


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_shield_takes_over_once_for_a_crossing_and_hands_the_mission_back(
    autopilot: str, tmp_path: Path
) -> None:
    """mission.toml: the intruder crosses the first leg on a collision course. The mission
    flies in AUTO until the certified filter would change its motion; the companion takes
    over (OFFBOARD / GUIDED) within the assumed switch delay, keeps the true separation,
    and hands AUTO back once clear; the mission then completes at its last waypoint."""
    sc = _mission(autopilot)
    ls = Lockstep(sc, CFG, tmp_path)
    modes = _fly(ls, sc.duration_s)
    s = ls.finish()
    runs = _runs([m for m in modes if m != "HOLD"])  # HOLD: before the start, PX4's end
    assert runs == ["MISSION", "OFFBOARD", "MISSION"], _runs(modes)
    assert ls.sim.mission_complete and s["reached_goal"], s
    assert s["violations"] == 0 and s["min_true_separation_m"] >= s["r_min_m"], s
    delays = ls.core.takeover_delays_s
    assert len(delays) == 1 and delays[0] <= CFG.daemon.takeover_delay_s, delays
    events = [e for r in read_ticks(tmp_path / "companion.mcap") for e in r["events"]]
    kinds = [e["kind"] for e in events if e["kind"].startswith("takeover")]
    assert kinds == ["takeover_start", "takeover_end"], events
    assert "handed back to" in next(e["detail"] for e in events if e["kind"] == "takeover_end")
    # One avoidance episode, said once at each end, naming the aircraft (not per report)
    starts = [e["detail"] for e in events if e["kind"] == "intervention_start"]
    assert len(starts) == 1 and starts[0].startswith("icao:C10007 at "), events
    conn = mavutil.mavlink_connection(str(tmp_path / "companion.tlog"), dialect="common")
    texts = []
    while (m := conn.recv_match(type="STATUSTEXT")) is not None:
        if m.get_srcComponent() == CFG.link.own_compid:
            texts.append((m.severity, m.text))
    conn.close()
    avoid = [(sev, t) for sev, t in texts if t.startswith("Avoidance")]
    assert [t.split(":")[0] for _, t in avoid] == ["Avoidance active", "Avoidance clear"], texts
    assert all(" XING " in t and " brg " in t for _, t in avoid), avoid  # its callsign
    assert [sev for sev, _ in avoid] == [M.MAV_SEVERITY_WARNING, M.MAV_SEVERITY_INFO]


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_shield_without_a_conflict_never_takes_over(autopilot: str, tmp_path: Path) -> None:
    """The same mission without traffic: no setpoint and no mode change ever leaves the
    companion (its .tlog), and the mission completes in AUTO."""
    sc = _mission(autopilot, traffic=False)
    ls = Lockstep(sc, CFG, tmp_path)
    modes = _fly(ls, sc.duration_s)
    s = ls.finish()
    assert "OFFBOARD" not in modes and ls.sim.mission_complete, _runs(modes)
    assert s["counters"]["setpoints_sent"] == 0 and ls.sim.counters.setpoints == 0
    conn = mavutil.mavlink_connection(str(tmp_path / "companion.tlog"), dialect="common")
    sent = set()
    while (m := conn.recv_match()) is not None:
        if m.get_srcComponent() == CFG.link.own_compid:
            sent.add(m.get_type() if m.get_type() != "COMMAND_LONG" else m.command)
    conn.close()
    assert M.MAV_CMD_DO_SET_MODE not in sent and "SET_POSITION_TARGET_LOCAL_NED" not in sent
    assert {"MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_ACK"} <= sent  # read it


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_pilots_mode_change_during_a_takeover_ends_it(autopilot: str, tmp_path: Path) -> None:
    """Taken over, a ground station selects POSCTL / LOITER: from the next HEARTBEAT the
    companion sends no setpoint and asks for no mode, and says why; the vehicle stays in
    the pilot's mode. Put back in AUTO, the mission resumes and shield watches again."""
    sc = _mission(autopilot)
    ls = Lockstep(sc, CFG, tmp_path)
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)

    def set_mode(main: int, sub: int = 0) -> None:
        msg = gcs.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, main, sub, 0, 0, 0, 0)
        ls.sim.receive(msg.pack(gcs))

    while ls.sim.mode is not Mode.OFFBOARD and ls.sim.t_s < 10.0:
        ls.step()
    assert ls.sim.mode is Mode.OFFBOARD and ls.core.takeover is not None
    _fly(ls, 1.0)
    pilot = (int(CopterMode.LOITER), 0) if autopilot == "ardupilot" else Mode.POSCTL.value
    set_mode(*pilot)
    _fly(ls, 1.5)  # a HEARTBEAT or two
    sent, modes_asked = ls.core.setpoints_sent, ls.sim.counters.received["COMMAND_LONG"]
    modes = _fly(ls, 5.0)
    assert ls.core.not_ready_reason.startswith("pilot took over"), ls.core.not_ready_reason
    assert not ls.core.commanding and ls.core.takeover is None
    assert ls.core.setpoints_sent == sent
    assert ls.sim.counters.received["COMMAND_LONG"] == modes_asked  # no mode asked for
    assert set(modes) == {"HOLD" if autopilot == "ardupilot" else "POSCTL"}
    auto = (int(CopterMode.AUTO), 0) if autopilot == "ardupilot" else Mode.MISSION.value
    set_mode(*auto)
    _fly(ls, 2.0)
    assert ls.core.pilot_override == "" and ls.core.not_ready_reason == ""
    s = ls.finish()
    assert s["violations"] == 0, s


@pytest.mark.slow
def test_the_pilot_putting_the_mission_back_during_a_takeover_ends_it(tmp_path: Path) -> None:
    """Taken over, a ground station selects AUTO.MISSION again: the takeover ends at the
    next HEARTBEAT and no setpoint follows; shield watches (no override stands) but leaves
    this encounter to the pilot: no new takeover until its avoidance episode has ended."""
    sc = _mission("px4")
    ls = Lockstep(sc, CFG, tmp_path)
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
    while ls.sim.mode is not Mode.OFFBOARD and ls.sim.t_s < 10.0:
        ls.step()
    _fly(ls, 1.0)
    assert ls.core.takeover is not None
    msg = gcs.command_long_encode(
        1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, *Mode.MISSION.value, 0, 0, 0, 0
    )
    ls.sim.receive(msg.pack(gcs))
    _fly(ls, 1.5)
    assert ls.core.takeover is None and not ls.core.commanding
    assert ls.core.pilot_override == "" and ls.core.not_ready_reason == ""
    sent = ls.core.setpoints_sent
    assert set(_fly(ls, 3.0)) == {"MISSION"} and ls.core.setpoints_sent == sent
    ls.finish()


@pytest.mark.slow
@pytest.mark.parametrize(("autopilot", "via_mavproxy"), [("px4", False), ("ardupilot", True)])
def test_shield_over_real_sockets(autopilot: str, via_mavproxy: bool, tmp_path: Path) -> None:
    """`sim-bridge` and `companion run` as processes over UDP (ArduCopter through MAVProxy),
    the mission uploaded by a pymavlink ground station: one takeover, handed back, the
    mission completed, the true separation kept."""
    sc = _mission(autopilot)
    s = run_realtime(sc, MISSION, CFG, tmp_path, via_mavproxy=via_mavproxy)
    assert s["exit_codes"] == {"sim_bridge": 0, "companion": 0}, s
    assert s["violations"] == 0 and s["reached_goal"], s
    conn = mavutil.mavlink_connection(s["logs"]["tlog"], dialect="common")
    asked: list[tuple[int, int]] = []
    shown: list[int] = []
    while (m := conn.recv_match()) is not None:
        if m.get_type() == "COMMAND_LONG" and m.command == M.MAV_CMD_DO_SET_MODE:
            asked.append((int(m.param2), int(m.param3)))
        vehicle = m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and m.autopilot != 8
        if vehicle and (not shown or shown[-1] != m.custom_mode):
            shown.append(m.custom_mode)
    conn.close()
    if autopilot == "ardupilot":
        take, back = (int(CopterMode.GUIDED), 0), (int(CopterMode.AUTO), 0)
        offboard, auto = int(CopterMode.GUIDED), int(CopterMode.AUTO)
    else:
        take, back = Mode.OFFBOARD.value, Mode.MISSION.value
        offboard, auto = Mode.OFFBOARD.custom_mode, Mode.MISSION.custom_mode
    assert take in asked and asked[-1] == back and asked.count(back) == 1, asked
    assert [m for m in shown if m in (offboard, auto)] == [auto, offboard, auto], shown


@pytest.mark.slow
def test_mavsdks_mission_plugin_uploads_and_flies_a_mission(tmp_path: Path) -> None:
    """MAVSDK's mission plugin (another client's implementation of the protocol) against a
    sim-bridge process as PX4: upload, start (AUTO.MISSION), finished, download."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan

    sim = SimProcess(MISSION, tmp_path, ["--duration", "40"])
    sc = load_scenario(MISSION).sim
    frame = LocalFrame(sc.home_lat_deg, sc.home_lon_deg, sc.home_alt_m)

    def item(n: float, e: float) -> MissionItem:
        lat, lon, _ = frame.to_geodetic(n, e, -40.0)
        nan = float("nan")  # MAVSDK's "not set"
        return MissionItem(
            latitude_deg=lat, longitude_deg=lon, relative_altitude_m=40.0, speed_m_s=8.0,
            is_fly_through=True, gimbal_pitch_deg=nan, gimbal_yaw_deg=nan,
            camera_action=MissionItem.CameraAction.NONE, loiter_time_s=nan,
            camera_photo_interval_s=1.0, acceptance_radius_m=2.0, yaw_deg=nan,
            camera_photo_distance_m=nan, vehicle_action=MissionItem.VehicleAction.NONE,
        )  # fmt: skip

    async def fly() -> tuple[bool, int]:
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{sim.client_port}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None
            mission = MissionAsync(system)
            await mission.upload_mission(MissionPlan([item(12.0, 0.0), item(12.0, 12.0)]))
            await mission.start_mission()
            deadline = time.monotonic() + 20.0
            while not await mission.is_mission_finished() and time.monotonic() < deadline:
                await asyncio.sleep(0.2)
            finished = await mission.is_mission_finished()
            plan = await mission.download_mission()
            return finished, len(plan.mission_items)

    try:
        finished, items = asyncio.run(fly())
    finally:
        sim.stop()
    assert finished and items == 2


@pytest.mark.slow
def test_monitor_mode_over_mavproxy_commands_nothing_and_alerts(tmp_path: Path) -> None:
    """Monitor mode on real sockets through MAVProxy, beside the mission the autopilot flies
    into the crossing intruder: the vehicle receives no setpoint and no mode change, while
    COLLISION and STATUSTEXT reach it (its autopilot forwards them to the ground station)."""
    cfg = dataclasses.replace(CFG, daemon=dataclasses.replace(CFG.daemon, mode="monitor"))
    s = run_realtime(_mission("px4"), MISSION, cfg, tmp_path, via_mavproxy=True)
    assert s["exit_codes"] == {"sim_bridge": 0, "companion": 0}, s
    got = s["sim_counters"]["received"]
    assert s["sim_counters"]["setpoints"] == 0 and "SET_POSITION_TARGET_LOCAL_NED" not in got
    assert got.get("COLLISION", 0) > 3 and got.get("STATUSTEXT", 0) >= 1, got
    conn = mavutil.mavlink_connection(s["logs"]["tlog"], dialect="common")
    commands, texts = set(), []
    while (m := conn.recv_match()) is not None:
        if m.get_srcComponent() != CFG.link.own_compid:
            continue
        if m.get_type() == "COMMAND_LONG":
            commands.add(m.command)
        elif m.get_type() == "STATUSTEXT":
            texts.append(m.text)
    conn.close()
    assert M.MAV_CMD_DO_SET_MODE not in commands, commands
    assert any(t.startswith("Avoidance would act: XING") for t in texts), texts


def test_the_mission_reader_asks_again_then_backs_off() -> None:
    """A vehicle that never answers MISSION_REQUEST_LIST is asked each second five times,
    then every 30 s; an answer resets that, and a changed item count reads it again."""
    from companion.link.codec import MissionCount, MissionCurrent, MissionItem
    from companion.link.mission import MissionReader

    reader = MissionReader()
    asked = [t for t in range(0, 120) if reader.poll(float(t)) == "list"]
    assert asked == [0, 1, 2, 3, 4, 34, 64, 94], asked
    assert reader.on_count(MissionCount(2), 120.0) == 0
    assert reader.poll(120.5) is None and reader.poll(121.0) == 0  # item 0 again after 1 s
    assert reader.on_item(MissionItem(0, 16, None), 121.2) == 1
    assert reader.on_item(MissionItem(1, 16, None), 121.3) == "ack" and reader.complete
    reader.on_current(MissionCurrent(122.0, 1, 2))
    reader.on_current(MissionCurrent(123.0, 0, 3))  # another mission was uploaded
    assert not reader.complete and reader.poll(123.0) == "list"
