"""The live view: a WebSocket client speaking the Foxglove protocol receives the channels
of a flying daemon (sim_bridge stepped in real time on the in-memory seam)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import struct
from pathlib import Path

import pytest

from companion.config import LiveViewConfig, load_config
from sim_bridge.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS
from tools.sitl import sitl_config

CFG = load_config(ROOT / "configs" / "companion.toml")


@pytest.mark.slow
def test_foxglove_client_receives_scene_tick_and_status(tmp_path: Path) -> None:
    import websockets

    from companion.daemon import Daemon
    from companion.link.transport import MemoryTransport
    from sim_bridge.core import SimBridge

    sc = load_scenario(SCENARIOS / "head_on.toml")
    cfg = sitl_config(sc, CFG, "memory", tmp_path)
    cfg = dataclasses.replace(cfg, liveview=LiveViewConfig(enabled=True, port=0, rate_hz=20.0))
    sim = SimBridge(sc, cfg.vehicle)
    ours, theirs = MemoryTransport.pair()
    got: dict[str, list[bytes]] = {}

    async def fly() -> Daemon:
        async with Daemon(cfg, tmp_path, vehicle=ours) as d:
            assert d.liveview is not None
            url = f"ws://127.0.0.1:{d.liveview.port}"
            async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:  # type: ignore[list-item]
                topics: dict[int, str] = {}
                while not topics:
                    msg = json.loads(await ws.recv())
                    if msg["op"] == "advertise":
                        topics = {c["id"]: c["topic"] for c in msg["channels"]}
                subs = [{"id": k, "channelId": c} for k, c in enumerate(topics)]
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                loop = asyncio.get_running_loop()
                t0 = loop.time()
                while loop.time() - t0 < 6.0:
                    while not theirs.queue.empty():
                        sim.receive(theirs.queue.get_nowait()[0])
                    for pkt in sim.step(0.01):
                        theirs.send(pkt)
                    try:
                        data = await asyncio.wait_for(ws.recv(), 0.01)
                    except TimeoutError:
                        continue
                    if isinstance(data, bytes) and data[0] == 0x01:  # opcode: message data
                        sub = int.from_bytes(data[1:5], "little")
                        got.setdefault(topics[subs[sub]["channelId"]], []).append(data[13:])
        return d

    daemon = asyncio.run(fly())
    assert set(got) == {"/companion/scene", "/companion/tick", "/companion/status"}
    assert len(got["/companion/tick"]) >= 40  # 20 Hz for most of 6 s
    ticks = [json.loads(b) for b in got["/companion/tick"]]
    assert any(t["commanding"] for t in ticks)
    ident = next(n["id"] for t in ticks for n in t["neighbors"])
    assert any(ident.encode() in s and b"own" in s for s in got["/companion/scene"])
    assert daemon.liveview is not None and daemon.liveview.errors == 0


def test_layout_shows_the_channels_the_live_view_serves() -> None:
    import re

    from companion.logs import liveview

    layout = json.loads((ROOT / "configs" / "foxglove-layout.json").read_text())
    text = json.dumps(layout["configById"])
    used = set(re.findall(r"/companion/[a-z]+", text))
    served = set(re.findall(r'"(/companion/[a-z]+)"', Path(liveview.__file__).read_text()))
    assert used and used <= served, (used, served)
    frames = set(re.findall(r'"(?:followTf|frameId)": "([a-z_]+)"', text))
    assert frames == {liveview.FRAME}


def test_a_vertical_only_bound_is_drawn_as_the_cylinder_the_error_lies_in() -> None:
    """A pressure altitude's offset (b_v of b) widens the region vertically only: the
    scene shows the cylinder ‖e_h‖ ≤ b − b_v, |e_z| ≤ b, and the ball when b_v = 0."""
    from companion.logs.liveview import LiveView, uncertainty_shape
    from companion.logs.record import NeighborRecord

    assert uncertainty_shape(12.0, 0.0) == ("sphere", 24.0, 24.0)
    assert uncertainty_shape(42.0, 30.0) == ("cylinder", 24.0, 84.0)
    view = LiveView(LiveViewConfig(enabled=True, port=0), 10.0, logging.getLogger("test"))
    sent: list[object] = []

    class Scene:  # the channel's log, kept instead of sent
        def log(self, msg: object, log_time: int) -> None:
            sent.append(msg)

    view.scene = Scene()  # type: ignore[assignment]

    def neighbor(ident: str, bound_m: float, vertical_m: float) -> NeighborRecord:
        return {
            "id": ident, "source": "adsb", "heard_as": [ident], "uas_id": "",
            "p_est_ned_m": [100.0, 50.0, -60.0], "v_est_ned_mps": [0.0, 0.0, 0.0],
            "bound_m": bound_m, "bound_vertical_m": vertical_m, "h": 30.0, "active": False,
        }  # fmt: skip

    record = {"own_p_ned_m": [0.0, 0.0, -50.0], "neighbors": [
        neighbor("icao:a", 42.0, 30.0), neighbor("icao:b", 12.0, 0.0)]}  # fmt: skip
    try:
        view.publish(record, 0)  # type: ignore[arg-type]
    finally:
        view.close()
    assert view.errors == 0 and len(sent) == 1
    scene = sent[0].encode()  # type: ignore[attr-defined]

    def size(x: float, y: float, z: float) -> bytes:  # a Vector3 as protobuf encodes it
        return b"".join(
            bytes([tag]) + struct.pack("<d", c)
            for tag, c in zip(b"\x09\x11\x19", (x, y, z), strict=True)
        )

    assert size(24.0, 24.0, 84.0) in scene  # the pressure altitude's cylinder
    assert size(84.0, 84.0, 84.0) not in scene  # not the ball of radius b
    assert size(24.0, 24.0, 24.0) in scene  # the geometric neighbor's ball
