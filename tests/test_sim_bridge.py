"""sim_bridge: PX4 behaviour, report model, bad input, and real clients over UDP."""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from companion.link.ardupilot import CopterMode
from companion.link.px4 import Mode
from companion.link.signing import wall_timestamp
from sim_bridge.core import SimBridge
from sim_bridge.scenario import Scenario, parse_scenario
from tests.conftest import SimProcess

VEL_MASK = 0b0000_1111_1100_0111  # velocity only


class Client:
    """An in-process MAVLink peer of a SimBridge (same encode/decode as over UDP)."""

    def __init__(self, sim: SimBridge, sysid: int = 245) -> None:
        self.sim = sim
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.rx = M.MAVLink(None)
        self.rx.robust_parsing = True
        self.msgs: list[Any] = []

    def send(self, msg: Any) -> None:
        self.sim.receive(msg.pack(self.mav))

    def run(
        self, seconds: float, dt: float = 0.02, setpoint: tuple[float, float, float] | None = None
    ) -> None:
        for _ in range(round(seconds / dt)):
            if setpoint is not None:
                self.send(
                    self.mav.set_position_target_local_ned_encode(
                        0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, *setpoint, 0, 0, 0, 0, 0
                    )
                )
            for pkt in self.sim.step(dt):
                self.msgs.extend(self.rx.parse_buffer(pkt) or [])

    def of(self, kind: str) -> list[Any]:
        return [m for m in self.msgs if m.get_type() == kind]

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(1, 1, cmd, 0, *p))
        self.run(0.04)
        acks = [a for a in self.of("COMMAND_ACK") if a.command == cmd]
        return int(acks[-1].result)


def _mode(sim: SimBridge) -> Mode:
    return sim.mode


def _scenario(report: dict[str, Any] | None = None, **intruder: Any) -> Scenario:
    spec = {
        "id": "I1",
        "icao": 0x123456,
        "callsign": "TEST1",
        "motion": {
            "kind": "straight",
            "p0_ned_m": [500.0, 0.0, -60.0],
            "v_ned_mps": [-5.0, 2.0, 0.0],
        },
        "report": report or {},
    } | intruder
    return parse_scenario(
        {
            "name": "t",
            "duration_s": 10.0,
            "own": {"start_ned_m": [0, 0, -50], "goal_ned_m": [100, 0, -50]},
            "intruder": [spec],
        }
    )


def test_heartbeat_modes_and_offboard_rules() -> None:
    sim = SimBridge(_scenario())
    c = Client(sim)
    c.run(1.1)
    hb = c.of("HEARTBEAT")[-1]
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO.LOITER: airborne start holds
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    offboard = (M.MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0)
    assert c.command(*offboard) == M.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoint stream
    c.run(0.5, setpoint=(3.0, 0.0, 0.0))
    assert c.command(*offboard) == M.MAV_RESULT_ACCEPTED
    p0 = sim.vehicle.state.p_ned_m.copy()
    c.run(3.0, setpoint=(3.0, 0.0, 0.0))
    assert _mode(sim) is Mode.OFFBOARD
    assert sim.vehicle.state.v_ned_mps[0] == pytest.approx(3.0, abs=0.05)
    assert sim.vehicle.state.p_ned_m[0] - p0[0] > 7.0
    # setpoints stop → HOLD after the offboard-loss timeout (1 s), with a STATUSTEXT
    c.run(0.9)
    assert _mode(sim) is Mode.OFFBOARD
    c.run(0.2)
    assert _mode(sim) is Mode.HOLD
    assert any("offboard setpoints lost" in t.text for t in c.of("STATUSTEXT"))
    c.run(1.0)
    assert c.of("HEARTBEAT")[-1].custom_mode == Mode.HOLD.custom_mode


def test_ardupilot_personality_guided_and_its_timeout() -> None:
    """`[sim] autopilot = "ardupilot"`: ArduCopter's HEARTBEAT and mode numbers; GUIDED is
    accepted without a setpoint stream (it holds until a target comes), follows velocity
    setpoints, and a target older than GUID_TIMEOUT (3 s) stops the vehicle, which holds
    and stays in GUIDED; SET_MODE works as DO_SET_MODE does; an unknown mode is refused."""
    sc = _scenario()
    sim = SimBridge(dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, autopilot="ardupilot")))
    c = Client(sim)
    c.run(1.1)
    hb = c.of("HEARTBEAT")[-1]
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.custom_mode == CopterMode.LOITER  # airborne start holds
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1.0, float(CopterMode.GUIDED)) == M.MAV_RESULT_ACCEPTED
    c.run(1.0)
    assert c.of("HEARTBEAT")[-1].custom_mode == CopterMode.GUIDED
    assert float(np.linalg.norm(sim.vehicle.state.v_ned_mps)) < 0.05  # no target yet: holds
    c.run(4.0, setpoint=(3.0, 0.0, 0.0))
    assert sim.vehicle.state.v_ned_mps[0] == pytest.approx(3.0, abs=0.05)
    c.run(2.9)  # the target is still followed until GUID_TIMEOUT ...
    assert sim.vehicle.state.v_ned_mps[0] == pytest.approx(3.0, abs=0.05)
    c.run(3.0)  # ... then dropped: stopped, holding, still GUIDED
    assert float(np.linalg.norm(sim.vehicle.state.v_ned_mps)) < 0.3
    assert _mode(sim) is Mode.OFFBOARD and c.of("HEARTBEAT")[-1].custom_mode == CopterMode.GUIDED
    c.send(c.mav.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, CopterMode.BRAKE))
    c.run(1.1)
    assert _mode(sim) is Mode.HOLD  # BRAKE holds (the simulator shows it as LOITER)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1.0, 99.0) == M.MAV_RESULT_UNSUPPORTED


def test_ardupilot_streams_nothing_until_asked() -> None:
    """ArduCopter's links start with every stream rate 0: HEARTBEAT only (and HOME_POSITION,
    GPS_GLOBAL_ORIGIN pushed once), no traffic; REQUEST_DATA_STREAM starts a group at its
    rate, start_stop 0 stops it, and ADSB_VEHICLE flows once its interval is set. PX4
    streams by default and ignores REQUEST_DATA_STREAM."""
    sc = _scenario(report={"rate_hz": 2.0})
    sim = SimBridge(dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, autopilot="ardupilot")))
    c = Client(sim)
    c.run(3.0)
    kinds = {m.get_type() for m in c.msgs}
    assert kinds == {"HEARTBEAT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"}, kinds
    assert len(c.of("GPS_GLOBAL_ORIGIN")) == 1
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1))
    c.msgs.clear()
    c.run(2.0)
    assert len(c.of("LOCAL_POSITION_NED")) == pytest.approx(20, abs=1)
    assert len(c.of("GLOBAL_POSITION_INT")) == pytest.approx(20, abs=1)
    assert not c.of("SYS_STATUS") and not c.of("ADSB_VEHICLE")
    rate_hz = 1e6 / 50_000
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 246.0, 1e6 / rate_hz) == M.MAV_RESULT_ACCEPTED
    c.msgs.clear()
    c.run(2.0)
    assert len(c.of("ADSB_VEHICLE")) == pytest.approx(4, abs=1)  # the report model's 2 Hz
    c.send(c.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 0))
    c.run(0.1)
    c.msgs.clear()
    c.run(1.0)
    assert not c.of("LOCAL_POSITION_NED")
    px4 = Client(SimBridge(sc))
    px4.send(px4.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 0, 0))
    px4.run(1.0)
    assert len(px4.of("LOCAL_POSITION_NED")) == pytest.approx(30, abs=1)
    assert px4.of("ADSB_VEHICLE")


def test_commands_and_streams() -> None:
    sim = SimBridge(
        parse_scenario(
            {
                "name": "g",
                "duration_s": 5.0,
                "own": {"start_ned_m": [0, 0, 0], "goal_ned_m": [1, 0, 0]},
            }
        )
    )
    c = Client(sim)
    c.run(2.0)
    kinds = {m.get_type() for m in c.msgs}
    for k in (
        "HEARTBEAT",
        "LOCAL_POSITION_NED",
        "GLOBAL_POSITION_INT",
        "ATTITUDE",
        "EXTENDED_SYS_STATE",
        "SYS_STATUS",
        "HOME_POSITION",
        "GPS_GLOBAL_ORIGIN",
        "ALTITUDE",
    ):
        assert k in kinds, k
    assert c.of("EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert not sim.armed
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 488.0 + 10.0) == M.MAV_RESULT_DENIED
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 488.0 + 10.0) == M.MAV_RESULT_ACCEPTED
    c.run(12.0)
    assert sim.mode is Mode.HOLD and sim.vehicle.state.p_ned_m[2] == pytest.approx(-10.0, abs=0.15)
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == M.MAV_RESULT_DENIED  # in the air
    n_before = len(c.of("LOCAL_POSITION_NED"))
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e5) == 0
    c.run(2.0)
    rate = (len(c.of("LOCAL_POSITION_NED")) - n_before) / 2.04
    assert rate == pytest.approx(10.0, abs=1.0)
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    assert c.of("AUTOPILOT_VERSION")
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == 0
    assert c.command(M.MAV_CMD_DO_SET_ROI_NONE) == M.MAV_RESULT_UNSUPPORTED
    assert c.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    c.run(15.0)
    assert not sim.airborne and not sim.armed
    assert c.of("EXTENDED_SYS_STATE")[-1].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    home = c.of("HOME_POSITION")[-1]
    assert (home.latitude, home.longitude) == (473977420, 85455940)


def test_bad_input_is_counted_never_raised() -> None:
    sim = SimBridge(_scenario())
    c = Client(sim)
    sim.receive(b"\xfd\x09\x00\x00garbage that is not mavlink" * 3)
    sim.receive(bytes(range(256)))
    c.send(
        c.mav.set_position_target_local_ned_encode(
            0, 7, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.send(
        c.mav.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, math.nan, 0, 0, 0, 0, 0, 0, 0
        )
    )
    c.send(c.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, math.nan, 0, 0, 0, 0, 0))
    c.send(
        c.mav.command_long_encode(
            1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, math.nan, 0, 0, 0, 0, 0
        )
    )
    c.run(0.1)
    r = sim.counters.rejected
    assert r["malformed frame"] >= 1
    assert r["wrong target system"] == 1
    assert r["non-finite setpoint"] == 1
    assert sim.setpoint is None
    assert np.all(np.isfinite(sim.vehicle.state.p_ned_m))


@pytest.mark.slow
def test_report_model_statistics() -> None:
    report = {
        "rate_hz": 2.0,
        "latency_s": 2.4,
        "pos_noise_m": 2.0,
        "vel_noise_mps": 0.3,
        "dropout": 0.2,
        "seed": 5,
        "altitude_type": "pressure",
    }
    sim = SimBridge(_scenario(report))
    rx = M.MAVLink(None)
    truth: dict[int, np.ndarray] = {}
    got: list[tuple[int, Any]] = []
    dt = 0.02
    for k in range(round(600 / dt)):
        truth[k + 1] = sim.neighbors[0].motion.p_ned_m.copy()
        for pkt in sim.step(dt):
            got += [
                (k + 1, m) for m in rx.parse_buffer(pkt) or [] if m.get_type() == "ADSB_VEHICLE"
            ]
        truth[k + 1] = sim.neighbors[0].motion.p_ned_m.copy()
    rate = len(got) / 600.0
    assert rate == pytest.approx(2.0 * 0.8, rel=0.06)
    lat_steps = round(2.4 / dt)
    err = []
    for k, m in got:
        assert m.ICAO_address == 0x123456 and m.tslc == 2 and m.callsign.startswith("TEST1")
        assert m.altitude_type == M.ADSB_ALTITUDE_TYPE_PRESSURE_QNH
        assert m.flags & M.ADSB_FLAGS_BARO_VALID and m.flags & M.ADSB_FLAGS_VALID_VELOCITY
        n, e, d = pymap3d.geodetic2ned(
            m.lat * 1e-7, m.lon * 1e-7, m.altitude * 1e-3, 47.397742, 8.545594, 488.0
        )
        err.append(np.array([n, e, d]) - truth[k - lat_steps])
    err_a = np.array(err)
    assert np.abs(err_a.mean(axis=0)).max() < 0.3  # latency honoured: no systematic offset
    assert err_a.std(axis=0) == pytest.approx([2.0, 2.0, 2.0], rel=0.1)


def test_position_only_flags() -> None:
    sim = SimBridge(_scenario({"velocity_valid": False}))
    c = Client(sim)
    c.run(3.0)
    msgs = c.of("ADSB_VEHICLE")
    assert msgs and all(not m.flags & M.ADSB_FLAGS_VALID_VELOCITY for m in msgs)
    assert all(m.flags & M.ADSB_FLAGS_VALID_COORDS for m in msgs)


def test_cooperative_neighbor_as_mavlink_system() -> None:
    sc = _scenario(announce="mavlink", sysid=42)
    sim = SimBridge(sc)
    c = Client(sim)
    c.run(3.0)
    coop = [m for m in c.of("GLOBAL_POSITION_INT") if m.get_srcSystem() == 42]
    assert len(coop) >= 5
    assert not c.of("ADSB_VEHICLE")


def test_truth_file(tmp_path: Path) -> None:
    sim = SimBridge(_scenario(), truth_path=tmp_path / "t.csv")
    for _ in range(250):
        sim.step(0.01)
    sim.close()
    with (tmp_path / "t.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["id"] for r in rows} == {"own", "I1"}
    assert float(rows[-1]["t_s"]) == pytest.approx(2.5)
    own = [r for r in rows if r["id"] == "own"]
    assert len(own) == 250


def test_signing_rejects_unsigned_clients() -> None:
    key = bytes(range(32))
    sim = SimBridge(_scenario(), signing_key=key)
    c = Client(sim)
    c.run(0.3, setpoint=(1.0, 0.0, 0.0))
    assert sim.counters.setpoints == 0
    c.mav.signing.secret_key = key
    c.mav.signing.sign_outgoing = True
    c.rx.signing.secret_key = key
    c.run(0.3, setpoint=(1.0, 0.0, 0.0))
    # signed, but with timestamps from 0: a new stream over a minute behind the vehicle's
    # wall-clock timestamp is refused (MAVLink signing rule)
    assert sim.counters.setpoints == 0
    c.mav.signing.timestamp = wall_timestamp()
    c.rx.signing.timestamp = wall_timestamp()
    c.run(0.3, setpoint=(1.0, 0.0, 0.0))
    assert sim.counters.setpoints > 0
    assert c.of("HEARTBEAT")


@pytest.mark.slow
def test_pymavlink_client_over_udp(sim_process: SimProcess) -> None:
    conn = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{sim_process.client_port}",
        source_system=245,
        source_component=190,
        dialect="common",
    )
    try:
        hb = conn.wait_heartbeat(timeout=5)
        assert hb is not None and hb.autopilot == M.MAV_AUTOPILOT_PX4
        assert conn.recv_match(type="ADSB_VEHICLE", blocking=True, timeout=5) is not None
        conn.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        start = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=3)
        t_end = time.monotonic() + 4.0
        mode_sent = False
        while time.monotonic() < t_end:
            conn.mav.set_position_target_local_ned_send(
                0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, 0.0, 4.0, 0.0, 0, 0, 0, 0, 0
            )
            if not mode_sent and time.monotonic() > t_end - 3.5:
                conn.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
                mode_sent = True
            time.sleep(0.05)
            while conn.recv_match(blocking=False) is not None:
                pass
        pos = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=3)
        assert pos.y - start.y > 8.0  # moved east as commanded
        assert pos.vy == pytest.approx(4.0, abs=0.2)
        t_stop = time.monotonic()
        hold = None
        while time.monotonic() - t_stop < 4.0:
            m = conn.recv_match(type=["HEARTBEAT", "STATUSTEXT"], blocking=True, timeout=1)
            if (
                m is not None
                and m.get_type() == "HEARTBEAT"
                and m.get_srcSystem() == 1
                and m.custom_mode == Mode.HOLD.custom_mode
            ):
                hold = time.monotonic() - t_stop
                break
        assert hold is not None and hold < 2.5  # 1 s timeout + heartbeat period
    finally:
        conn.close()
    assert sim_process.stop() in (0, -15)
    with sim_process.truth.open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows and rows[0]["id"] == "own"


@pytest.mark.slow
def test_mavsdk_client_over_udp(sim_process: SimProcess) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
    from mavsdk.asyncio.plugins.transponder import TransponderAsync

    async def scenario() -> None:
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as mav:
            await mav.add_any_connection(f"udpin://127.0.0.1:{sim_process.client_port}")
            system = await mav.first_autopilot(timeout_s=10.0)
            assert system is not None
            tel, off = TelemetryAsync(system), OffboardAsync(system)
            act, trans = ActionAsync(system), TransponderAsync(system)
            async for pv in tel.subscribe_position_velocity_ned():
                start_n = pv.position.north_m
                assert pv.position.down_m == pytest.approx(-50.0, abs=0.5)
                break
            async for adsb in trans.subscribe_transponder():
                assert adsb.icao_address == 0xC0FFEE and adsb.callsign.startswith("HEADON1")
                break
            await act.arm()
            await off.set_velocity_ned(VelocityNedYaw(3.0, 0.0, 0.0, 0.0))
            await off.start()
            await asyncio.sleep(3.0)
            pv = await tel.position_velocity_ned()
            assert pv.position.north_m - start_n > 6.0
            assert pv.velocity.north_m_s == pytest.approx(3.0, abs=0.2)
            assert await tel.flight_mode() == FlightMode.OFFBOARD
            await off.stop()
            await asyncio.sleep(1.5)
            assert await tel.flight_mode() == FlightMode.HOLD

    asyncio.run(asyncio.wait_for(scenario(), 40))


def test_a_report_generator_has_nothing_to_do_before_its_next_event() -> None:
    """What the simulator's skip rests on: a poll before `next_event_s` returns nothing and
    changes nothing (the same reports follow, at the same times, as from a generator polled
    every step); one at or after it is where reports are drawn and delivered."""
    from sim_bridge.reports import ReportGenerator
    from sim_bridge.scenario import ReportModel

    model = ReportModel(rate_hz=2.0, latency_s=0.3, pos_noise_m=2.0, dropout=0.2, seed=5)
    every, skipping = ReportGenerator("X", model), ReportGenerator("X", model)
    got_every: list[tuple[float, list[float]]] = []
    got_skipping: list[tuple[float, list[float]]] = []
    skipped = 0
    for k in range(1, 3001):  # 30 s at 100 Hz, a straight truth
        t = k * 0.01
        p, v = np.array([5.0 * t, 0.0, -50.0]), np.array([5.0, 0.0, 0.0])
        idle = t + 1e-12 < every.next_event_s
        before = every.next_event_s
        out = every.poll(t, p, v)
        if idle:
            assert out == [] and every.next_event_s == before
        got_every += [(r.t_s, r.p_ned_m.tolist()) for r in out]
        if t + 1e-12 < skipping.next_event_s:
            skipped += 1  # never polled
            continue
        got_skipping += [(r.t_s, r.p_ned_m.tolist()) for r in skipping.poll(t, p, v)]
    assert len(got_every) > 40 and got_skipping == got_every
    assert skipped > 2500  # most steps have nothing to do
