"""Real-time UDP face of the simulator (PX4 SITL conventions by default).

The vehicle binds `bind` (127.0.0.1:14580) and sends to `target` (127.0.0.1:14540, where
an offboard program such as the companion or MAVSDK listens) and to every address a
datagram came from, as PX4's onboard link does.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import time

from sim_bridge.core import SimBridge

Addr = tuple[str, int]


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, sim: SimBridge, peers: set[Addr]) -> None:
        self.sim = sim
        self.peers = peers

    def datagram_received(self, data: bytes, addr: tuple[str | object, int]) -> None:
        self.peers.add((str(addr[0]), int(addr[1])))
        self.sim.receive(data)


def parse_addr(text: str) -> Addr:
    """'host:port' → (host, port)."""
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"address {text!r} is not host:port")
    return host, int(port)


async def run_realtime(
    sim: SimBridge,
    bind: Addr = ("127.0.0.1", 14580),
    target: Addr | None = ("127.0.0.1", 14540),
    step_s: float = 0.01,
    duration_s: float | None = None,
    logger: logging.Logger | None = None,
) -> None:
    """Step `sim` against the wall clock until `duration_s` (sim time) or SIGINT/SIGTERM."""
    log = logger or logging.getLogger(__name__)
    loop = asyncio.get_running_loop()
    peers: set[Addr] = {target} if target else set()
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _Protocol(sim, peers), local_addr=bind
    )
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    log.info("sim_bridge on %s:%d, sending to %s", bind[0], bind[1], sorted(peers))
    t0 = loop.time()
    k = 0
    try:
        while not stop.is_set() and (duration_s is None or sim.t_s < duration_s):
            k += 1
            delay = t0 + k * step_s - loop.time()
            if delay < -0.5:  # fell far behind (machine stalled): resynchronise, never burst
                t0, k = loop.time(), 0
            elif delay > 0:
                await asyncio.sleep(delay)
            sim.utc0_s = time.time() - sim.t_s  # Remote ID time stamps follow the wall clock
            for pkt in sim.step(step_s):
                for peer in tuple(peers):
                    transport.sendto(pkt, peer)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        transport.close()
        sim.close()
