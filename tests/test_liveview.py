"""The live view: a WebSocket client speaking the Foxglove protocol receives the channels
of a flying daemon (sim_bridge stepped in real time on the in-memory seam)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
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
