"""`companion bench mqtt`: the fleet feed under load through a real mosquitto.

`publishers` simulated fleet members (one MQTT connection each, in a separate process) fly
straight at `speed_mps` with random headings over a square of `area_km` and publish their
position at `rate_hz` to their geohash cell, exactly as a companion does. `companions`
receivers, each the daemon's own `MqttLink` (fleet on, standing still at a random place),
subscribe to their 3 x 3 cell block. Measured per receiver over `duration_s`: received
reports per second, end-to-end latency (publish → decoded, one clock: same machine), the
share of received reports from farther than `relevant_m` (irrelevant traffic), and the
publishers that were inside the block's guaranteed radius (the smaller cell side) at the
end but were never heard (missed). The same is measured for a receiver subscribed to the
whole feed (`fleet/#`), the no-partition baseline.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import multiprocessing as mp
import random
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiomqtt
import numpy as np

from companion.config import MqttConfig
from companion.fleet import geohash
from companion.fleet.feed import FleetReport, decode_report, encode_report, report_topic
from companion.fleet.mqtt import MqttLink
from companion.geodesy import LocalFrame

from .broker import Mosquitto

_FRAME = LocalFrame(47.3977, 8.5456, 0.0)


def _geodetic(n_m: float, e_m: float) -> tuple[float, float]:
    lat, lon, _ = _FRAME.to_geodetic(n_m, e_m, 0.0)
    return lat, lon


def _local(lat: float, lon: float) -> tuple[float, float]:
    n, e, _ = _FRAME.to_ned(lat, lon, 0.0)
    return n, e


@dataclass
class _Flyer:
    n_m: float
    e_m: float
    vn: float
    ve: float

    def move(self, dt: float, half_m: float) -> None:
        self.n_m += self.vn * dt
        self.e_m += self.ve * dt
        if abs(self.n_m) > half_m:
            self.vn = -self.vn
        if abs(self.e_m) > half_m:
            self.ve = -self.ve


def _flyers(count: int, half_m: float, speed: float, seed: int) -> list[_Flyer]:
    rng = random.Random(seed)
    out = []
    for _ in range(count):
        hdg = rng.uniform(0, 2 * math.pi)
        out.append(
            _Flyer(
                rng.uniform(-half_m, half_m),
                rng.uniform(-half_m, half_m),
                speed * math.cos(hdg),
                speed * math.sin(hdg),
            )
        )
    return out


def _publishers_main(
    port: int,
    count: int,
    rate_hz: float,
    half_m: float,
    speed: float,
    precision: int,
    seed: int,
    ready: Any,
    stop: Any,
    positions: Any,
    sent: Any,
) -> None:
    """Child process: `count` MQTT clients publishing fleet reports until `stop`; `sent`
    counts what they published."""

    async def one(i: int, fl: _Flyer, connected: list[int]) -> None:
        name = f"pub-{i:04d}"
        async with aiomqtt.Client("127.0.0.1", port, identifier=name, keepalive=30) as c:
            connected.append(i)
            period = 1.0 / rate_hz
            await asyncio.sleep(random.uniform(0, period))
            last = time.monotonic()
            while not stop.is_set():
                now = time.monotonic()
                fl.move(now - last, half_m)
                last = now
                lat, lon = _geodetic(fl.n_m, fl.e_m)
                positions[2 * i], positions[2 * i + 1] = fl.n_m, fl.e_m
                rep = FleetReport(name, time.time(), lat, lon, 500.0, (fl.vn, fl.ve, 0.0), 5.0)
                await c.publish(
                    report_topic("fleet", lat, lon, precision, name), encode_report(rep)
                )
                sent.value += 1
                await asyncio.sleep(period)

    async def main() -> None:
        flyers = _flyers(count, half_m, speed, seed)
        connected: list[int] = []
        tasks = []
        for i, fl in enumerate(flyers):
            tasks.append(asyncio.create_task(one(i, fl, connected)))
            if i % 50 == 49:
                await asyncio.sleep(0.2)  # do not storm the broker with connects
        while len(connected) < count and not stop.is_set():
            await asyncio.sleep(0.1)
        ready.set()
        await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(main())


@dataclass
class _Receiver:
    name: str
    n_m: float
    e_m: float
    latencies_ms: list[float] = field(default_factory=list)
    distances_m: list[float] = field(default_factory=list)
    heard: set[str] = field(default_factory=set)

    def take(self, rep: FleetReport, age_s: float) -> None:
        n, e = _local(rep.lat_deg, rep.lon_deg)
        self.latencies_ms.append(age_s * 1e3)
        self.distances_m.append(math.hypot(n - self.n_m, e - self.e_m))
        self.heard.add(rep.sender)


def _row(
    label: str,
    receivers: list[_Receiver],
    seconds: float,
    relevant_m: float,
    nearby: list[set[str]],
) -> dict[str, Any]:
    rates = [len(r.latencies_ms) / seconds for r in receivers]
    lat = np.concatenate([np.asarray(r.latencies_ms) for r in receivers] or [np.zeros(1)])
    dist = np.concatenate([np.asarray(r.distances_m) for r in receivers] or [np.zeros(1)])
    missed = sum(len(near - r.heard) for r, near in zip(receivers, nearby, strict=True))
    return {
        "subscription": label,
        "receivers": len(receivers),
        "rx_per_receiver_hz": float(np.mean(rates)),
        "rx_min_hz": float(np.min(rates)),
        "rx_max_hz": float(np.max(rates)),
        "latency_p50_ms": float(np.percentile(lat, 50)),
        "latency_p99_ms": float(np.percentile(lat, 99)),
        "irrelevant_share": float(np.mean(dist > relevant_m)) if dist.size else 0.0,
        "missed_nearby": missed,
    }


def bench_mqtt(
    publishers: int = 500,
    rate_hz: float = 2.0,
    companions: int = 10,
    duration_s: float = 20.0,
    precision: int = 6,
    area_km: float = 20.0,
    speed_mps: float = 10.0,
    relevant_m: float = 1000.0,
    seed: int = 1,
) -> dict[str, Any]:
    """Run the load described in the module docstring; returns rows and the setup."""
    half_m = area_km * 500.0
    with tempfile.TemporaryDirectory() as tmp, Mosquitto(Path(tmp)) as broker:
        ctx = mp.get_context("spawn")
        ready, stop = ctx.Event(), ctx.Event()
        positions = ctx.Array("d", 2 * publishers, lock=False)
        sent = ctx.Value("q", 0, lock=False)
        proc = ctx.Process(
            target=_publishers_main,
            args=(
                broker.port,
                publishers,
                rate_hz,
                half_m,
                speed_mps,
                precision,
                seed,
                ready,
                stop,
                positions,
                sent,
            ),
            name="bench-publishers",
        )
        proc.start()
        try:
            rows = asyncio.run(
                _measure(
                    broker.port,
                    publishers,
                    companions,
                    duration_s,
                    precision,
                    half_m,
                    relevant_m,
                    seed,
                    ready,
                    positions,
                    sent,
                )
            )
        finally:
            stop.set()
            proc.join(20)
            if proc.is_alive():
                proc.kill()
                proc.join(5)
    ns_m, ew_m = geohash.cell_size_m(precision, _FRAME.lat0_deg)
    return {
        "rows": rows,
        "setup": {
            "publishers": publishers,
            "rate_hz": rate_hz,
            "offered_msgs_per_s": publishers * rate_hz,
            "area_km": area_km,
            "speed_mps": speed_mps,
            "geohash_precision": precision,
            "cell_m": [round(ns_m), round(ew_m)],
            "guaranteed_radius_m": round(min(ns_m, ew_m)),
            "relevant_m": relevant_m,
            "duration_s": duration_s,
        },
    }


async def _measure(
    port: int,
    publishers: int,
    companions: int,
    duration_s: float,
    precision: int,
    half_m: float,
    relevant_m: float,
    seed: int,
    ready: Any,
    positions: Any,
    sent: Any,
) -> list[dict[str, Any]]:
    rng = random.Random(seed + 1)
    receivers = [
        _Receiver(
            f"companion-{k}", rng.uniform(-0.8, 0.8) * half_m, rng.uniform(-0.8, 0.8) * half_m
        )
        for k in range(companions)
    ]
    cfg = MqttConfig(
        enabled=True,
        port=port,
        fleet=True,
        geohash_precision=precision,
        fleet_publish_hz=1.0,
        status_hz=1.0,
    )
    measuring = asyncio.Event()

    def own(r: _Receiver) -> FleetReport:
        lat, lon = _geodetic(r.n_m, r.e_m)
        return FleetReport(r.name, time.time(), lat, lon, 500.0, (0.0, 0.0, 0.0), 5.0)

    def sink(r: _Receiver) -> Callable[[FleetReport, float], None]:
        def take(rep: FleetReport, age_s: float) -> None:
            if measuring.is_set():
                r.take(rep, age_s)

        return take

    def source(r: _Receiver) -> Callable[[], FleetReport]:
        return lambda: own(r)

    links = [MqttLink(cfg, r.name, lambda: None, source(r), sink(r)) for r in receivers]
    everything = _Receiver("all", receivers[0].n_m, receivers[0].e_m)
    stop = asyncio.Event()

    async def firehose() -> None:
        async with aiomqtt.Client("127.0.0.1", port, identifier="bench-all") as c:
            await c.subscribe("fleet/#")
            async for m in c.messages:
                if not measuring.is_set() or not isinstance(m.payload, bytes):
                    continue
                now = time.time()
                rep = decode_report(str(m.topic), m.payload, "fleet", "all", now, 3.0, 0.5)
                if isinstance(rep, FleetReport):
                    everything.take(rep, now - rep.t_unix_s)

    async with asyncio.TaskGroup() as tg:
        tasks = [tg.create_task(link.run(stop), name=f"bench-{link.ident}") for link in links]
        hose = tg.create_task(firehose(), name="bench-firehose")
        while not ready.is_set():
            await asyncio.sleep(0.1)
        await asyncio.sleep(2.0)  # subscriptions settle
        measuring.set()
        t0, sent0 = time.monotonic(), sent.value
        await asyncio.sleep(duration_s)
        measuring.clear()
        seconds = time.monotonic() - t0
        sent_per_s = (sent.value - sent0) / seconds
        stop.set()
        hose.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.gather(*tasks)
    radius = min(geohash.cell_size_m(precision, _FRAME.lat0_deg))
    pos = np.frombuffer(positions, dtype=float).reshape(publishers, 2)
    nearby: list[set[str]] = []
    for r in [*receivers, everything]:
        d = np.hypot(pos[:, 0] - r.n_m, pos[:, 1] - r.e_m)
        nearby.append({f"pub-{i:04d}" for i in np.flatnonzero(d < 0.9 * radius)})
    by_rx: dict[str, Any] = defaultdict(int)
    for link in links:
        for k, v in link.rejected.items():
            by_rx[k] += v
    rows = [
        _row(f"geohash p{precision} 3x3", receivers, seconds, relevant_m, nearby[:-1]),
        _row("fleet/# (no partition)", [everything], seconds, relevant_m, nearby[-1:]),
    ]
    rows[0]["rejected"] = dict(by_rx)
    for row in rows:
        row["sent_msgs_per_s"] = sent_per_s
    return rows
