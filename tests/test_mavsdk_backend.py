"""The MAVSDK backend against sim_bridge: scenarios, dead tick → setpoints stop, errors."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from companion.config import load_config
from companion.daemon import Daemon
from companion.link.mavsdk_backend import MavsdkTransport, mavsdk_url
from companion.link.px4 import Mode
from sim_bridge.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS, SimProcess, run_sitl_processes
from tools.sitl import sitl_config

CFG = load_config(ROOT / "configs" / "companion.toml")


def test_connection_strings() -> None:
    assert mavsdk_url("udpin:127.0.0.1:14540") == "udpin://127.0.0.1:14540"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("/dev/ttyACM0,921600") == "serial:///dev/ttyACM0:921600"


@pytest.mark.slow
def test_bundled_scenarios_through_mavsdk(tmp_path: Path) -> None:
    """Three intruders at the flight configuration and the paper's scenario at its own,
    side by side through MAVSDK (the pymavlink path flies them all in lockstep)."""
    names = ["converging3", "paper"]
    for name, s in run_sitl_processes(names, tmp_path, backend="mavsdk").items():
        assert s["violations"] == 0, (name, s)
        assert s["reached_goal"], (name, s)


def _watch_modes(port: int, seconds: float) -> list[tuple[float, int]]:
    """(monotonic time, custom_mode) of the simulator's heartbeats, as a GCS would see them."""
    conn = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=250, dialect="common"
    )
    out: list[tuple[float, int]] = []
    t_end = time.monotonic() + seconds
    try:
        while time.monotonic() < t_end:
            conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.3)
            if m is not None and m.get_srcSystem() == 1:
                out.append((time.monotonic(), int(m.custom_mode)))
    finally:
        conn.close()
    return out


@pytest.mark.slow
@pytest.mark.parametrize("watchdog", [True, False])
def test_dead_control_tick_stops_setpoints(watchdog: bool, tmp_path: Path) -> None:
    """Kill the control-tick task: with the watchdog, MAVSDK's 20 Hz re-sending stops and
    the vehicle holds; without it (documenting MAVSDK's behaviour) offboard carries on."""
    sim = SimProcess(SCENARIOS / "head_on.toml", tmp_path)
    sc = load_scenario(SCENARIOS / "head_on.toml")
    cfg = sitl_config(sc, CFG, f"udpin:127.0.0.1:{sim.client_port}", tmp_path)
    cfg = dataclasses.replace(cfg, link=dataclasses.replace(cfg.link, backend="mavsdk"))
    modes: list[tuple[float, int]] = []
    killed_at = 0.0

    async def fly() -> MavsdkTransport:
        nonlocal killed_at
        tr = MavsdkTransport(cfg.link, stale_setpoint_s=0.25 if watchdog else 1e9)
        await tr.open()
        try:
            async with Daemon(cfg, tmp_path, vehicle=tr) as daemon:
                watcher = asyncio.get_running_loop().run_in_executor(
                    None, _watch_modes, sim.vehicle_port, 14.0
                )
                await asyncio.sleep(8.0)
                assert daemon.core.status is not None and daemon.core.status.offboard
                next(t for t in daemon._tasks if t.get_name() == "control-tick").cancel()
                killed_at = time.monotonic()
                modes.extend(await watcher)
        finally:
            await tr.aclose()
        return tr

    try:
        tr = asyncio.run(fly())
    finally:
        sim.stop()
    before = [m for t, m in modes if t < killed_at]
    after = [m for t, m in modes if t > killed_at + 2.0]
    assert before and before[-1] == Mode.OFFBOARD.custom_mode
    if watchdog:
        assert after and all(m == Mode.HOLD.custom_mode for m in after)
        assert tr.watchdog_stops == 1
    else:
        assert after and all(m == Mode.OFFBOARD.custom_mode for m in after)


@pytest.mark.slow
def test_offboard_rejected_is_translated(tmp_path: Path) -> None:
    sim = SimProcess(SCENARIOS / "head_on.toml", tmp_path)
    link = dataclasses.replace(
        CFG.link, vehicle=f"udpin:127.0.0.1:{sim.client_port}", backend="mavsdk"
    )

    async def go() -> MavsdkTransport:
        tr = MavsdkTransport(link)
        await tr.open()
        try:
            enc = M.MAVLink(None, srcSystem=1, srcComponent=191)
            tr.send(
                bytes(
                    enc.command_long_encode(
                        1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0
                    ).pack(enc)
                )
            )
            await asyncio.sleep(2.0)
            tr.send(bytes(enc.statustext_encode(4, b"hello").pack(enc)))
        finally:
            await tr.aclose()
        return tr

    try:
        tr = asyncio.run(go())
    finally:
        sim.stop()
    assert any("offboard.start() failed" in e for e in tr.errors), tr.errors
    assert tr.dropped_out["STATUSTEXT"] == 1


@pytest.mark.slow
def test_connection_lost_and_back(tmp_path: Path) -> None:
    """The autopilot vanishes for 3 s and comes back: the companion stops commanding (own
    state lost, logged), then resumes and takes offboard again through MAVSDK."""
    first = SimProcess(SCENARIOS / "head_on.toml", tmp_path / "a")
    sc = load_scenario(SCENARIOS / "head_on.toml")
    cfg = sitl_config(sc, CFG, f"udpin:127.0.0.1:{first.client_port}", tmp_path)
    cfg = dataclasses.replace(cfg, link=dataclasses.replace(cfg.link, backend="mavsdk"))
    second: SimProcess | None = None

    async def fly() -> tuple[int, int, str]:
        nonlocal second
        async with Daemon(cfg, tmp_path) as daemon:
            await asyncio.sleep(6.0)
            first.stop()
            await asyncio.sleep(3.0)
            lost = daemon.core.not_ready_reason
            sent_before = daemon.core.setpoints_sent
            second = SimProcess(
                SCENARIOS / "head_on.toml",
                tmp_path / "b",
                ports=(first.vehicle_port, first.client_port),
            )
            await asyncio.sleep(10.0)
            return sent_before, daemon.core.setpoints_sent, lost

    try:
        sent_before, sent_after, lost = asyncio.run(fly())
    finally:
        first.stop()
        if second is not None:
            second.stop()
    assert lost == "own state lost"
    assert sent_after > sent_before + 200
    assert second is not None
    with second.truth.open() as fh:
        modes = [line.split(",")[8] for line in fh if ",own," in line]
    assert "OFFBOARD" in modes
