"""The daemon's MQTT side (aiomqtt): live status and events out, fleet reports in and out.

`MqttLink.run` is one named task of the daemon. It connects, publishes, subscribes and, when
the broker goes away, reconnects with exponential backoff (with jitter) until the daemon
stops. The control tick never waits on it: the tick only hands over events
(`MqttLink.event`, a bounded queue whose overflow is counted) and the status loop reads the
newest tick record when it is due. Received fleet reports go to a callback on the event
loop, like received MAVLink.

Topics (documented with their JSON schemas in docs/mqtt.md, docs/schemas/):
    {topic_prefix}/{id}/status        QoS 0, every 1/status_hz    companion.status/1
    {topic_prefix}/{id}/events        QoS 1, on each transition   companion.event/1
    {topic_prefix}/{id}/availability  QoS 1, retained; last will  companion.availability/1
    {fleet_prefix}/{geohash}/{id}     QoS 0, every 1/fleet_publish_hz, companion.fleet_report/1

ACL check: after connecting the link subscribes to its own availability topic; when the
broker does not hand back the retained "online" it was just given within `acl_check_s`, the
broker is dropping our publications (an ACL refuses them; MQTT 3.1.1 has no error for
that) and a warning says so. Refused subscriptions are logged from the SUBACK codes.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import random
import ssl
import time
from collections import Counter, deque
from collections.abc import Awaitable, Callable
from typing import Any

import aiomqtt
from aiomqtt.exceptions import MqttConnectError

from companion.config import MqttConfig
from companion.errors import ConfigError
from companion.fleet.feed import (
    FleetReport,
    decode_report,
    encode_report,
    report_topic,
    subscriptions,
)
from companion.logs.record import TickRecord

STATUS_SCHEMA = "companion.status/1"
EVENT_SCHEMA = "companion.event/1"
AVAILABILITY_SCHEMA = "companion.availability/1"

StatusSource = Callable[[], dict[str, Any] | None]


def _tls_context(c: MqttConfig) -> ssl.SSLContext | None:
    """The TLS context of `[mqtt]`, its files read once when the link is made; a missing or
    unreadable file is a ConfigError that names its key."""
    if not c.tls:
        return None
    key = "ca_file"
    try:
        ctx = ssl.create_default_context(cafile=c.ca_file or None)
        if c.cert_file:
            key = "cert_file/key_file"
            ctx.load_cert_chain(c.cert_file, c.key_file)
    except (OSError, ssl.SSLError) as exc:
        value = c.ca_file if key == "ca_file" else c.cert_file
        raise ConfigError(f"mqtt.{key} = {value!r}: {exc.strerror or exc}") from exc
    return ctx


ReportSource = Callable[[], FleetReport | None]
ReportSink = Callable[[FleetReport, float], None]


def _json(doc: dict[str, Any]) -> bytes:
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


def status_document(ident: str, record: TickRecord, extra: dict[str, Any]) -> dict[str, Any]:
    """A `companion.status/1` message from a tick record (flightlog.TICK_SCHEMA); the link
    adds its `seq` when it publishes."""
    return {
        "schema": STATUS_SCHEMA,
        "id": ident,
        "t_unix_s": time.time(),
        "t_s": record["t_s"],
        "commanding": record["commanding"],
        "not_ready": record["not_ready"],
        "own_p_ned_m": record["own_p_ned_m"],
        "own_v_ned_mps": record["own_v_ned_mps"],
        "u_nom_ned_mps": record["u_nom_ned_mps"],
        "u_cmd_ned_mps": record["u_cmd_ned_mps"],
        "intervening": record["action"] not in ("pass", "none"),
        "action": record["action"],
        "qp_status": record["qp_status"],
        "soft_status": record["soft_status"],
        "reason": record["reason"],
        "timing": {
            "solve_time_us": record["solve_time_us"],
            "compute_us": record["compute_us"],
            "jitter_ms": record.get("jitter_ms", 0.0),
        },
        "neighbors": record["neighbors"],
        "threat": record["threat"],
    } | extra


class MqttLink:
    """One companion's MQTT client; see the module docstring."""

    def __init__(
        self,
        cfg: MqttConfig,
        ident: str,
        status: StatusSource,
        own_report: ReportSource | None = None,
        on_report: ReportSink | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.cfg = cfg
        self.ident = ident
        self._status = status
        self._own_report = own_report
        self._on_report = on_report
        self._log = logger or logging.getLogger(__name__)
        base = f"{cfg.topic_prefix}/{ident}"
        self.status_topic = f"{base}/status"
        self.events_topic = f"{base}/events"
        self.availability_topic = f"{base}/availability"
        self._events: deque[dict[str, Any]] = deque()
        self._events_ready = asyncio.Event()
        self._event_seq = 0
        self._status_seq = 0
        self._subscribed: set[str] = set()
        self._echo = asyncio.Event()
        self._online = b""
        self._inflight: asyncio.Future[None] | None = None
        self.connected = False
        self.counters: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self._tls = _tls_context(cfg)

    # -- called from the control path: never blocks --------------------------------------------
    def event(self, kind: str, detail: str, t_s: float) -> None:
        """Queue an event for QoS-1 publication (kept across reconnects, bounded)."""
        self._event_seq += 1
        if len(self._events) >= self.cfg.events_queue:
            self._events.popleft()
            self.counters["events_dropped"] += 1
        self._events.append(
            {
                "schema": EVENT_SCHEMA,
                "id": self.ident,
                "seq": self._event_seq,
                "t_s": t_s,
                "t_unix_s": time.time(),
                "kind": kind,
                "detail": detail,
            }
        )
        self._events_ready.set()

    # -- connection -----------------------------------------------------------------------------
    def _availability(self, online: bool) -> bytes:
        return _json(
            {
                "schema": AVAILABILITY_SCHEMA,
                "id": self.ident,
                "online": online,
                "t_unix_s": time.time(),
            }
        )

    def _client(self) -> aiomqtt.Client:
        c = self.cfg
        return aiomqtt.Client(
            c.host,
            c.port,
            identifier=self.ident,
            username=c.username or None,
            password=c.password or None,
            tls_context=self._tls,
            keepalive=c.keepalive_s,
            timeout=5.0,
            will=aiomqtt.Will(self.availability_topic, self._availability(False), 1, True),
            max_queued_incoming_messages=10_000,
            logger=self._log,
        )

    async def run(self, stop: asyncio.Event) -> None:
        """Connect, serve, reconnect with backoff until `stop` is set; never raises for a
        broker problem (each is logged and counted)."""
        delay = self.cfg.reconnect_min_s
        while not stop.is_set():
            try:
                async with self._client() as client:
                    self.connected = True
                    self.counters["connects"] += 1
                    self._log.info("MQTT connected to %s:%d", self.cfg.host, self.cfg.port)
                    delay = self.cfg.reconnect_min_s
                    await self._session(client, stop)
            except aiomqtt.MqttError as exc:
                self._lost(exc, delay)
            except (OSError, ssl.SSLError, ValueError) as exc:
                self._lost(exc, delay)
            finally:
                self.connected = False
                self._subscribed.clear()
            if stop.is_set():
                break
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), delay * random.uniform(0.8, 1.2))
            delay = min(2.0 * delay, self.cfg.reconnect_max_s)

    def _lost(self, exc: BaseException, delay_s: float) -> None:
        text = str(exc) or type(exc).__name__
        key = "connect refused" if isinstance(exc, MqttConnectError) else "connection lost"
        self.counters[key] += 1
        if self.connected:
            self.counters["disconnects"] += 1
        self._log.warning(
            "MQTT %s:%d: %s (%s); retrying in about %.1f s",
            self.cfg.host,
            self.cfg.port,
            key,
            text,
            delay_s,
        )

    async def _session(self, client: aiomqtt.Client, stop: asyncio.Event) -> None:
        failure: list[BaseException] = []
        failed = asyncio.Event()

        async def guard(coro: Awaitable[None]) -> None:
            try:
                await coro
            except (aiomqtt.MqttError, OSError) as exc:
                failure.append(exc)
                failed.set()

        self._echo.clear()
        self._online = self._availability(True)
        await client.publish(self.availability_topic, self._online, 1, True, timeout=5.0)
        await self._subscribe(client, [self.availability_topic])
        async with asyncio.TaskGroup() as tg:
            tasks = [
                tg.create_task(guard(self._receive(client)), name="mqtt-receive"),
                tg.create_task(guard(self._publish_status(client)), name="mqtt-status"),
                tg.create_task(guard(self._publish_events(client)), name="mqtt-events"),
                tg.create_task(self._acl_check(), name="mqtt-acl-check"),
            ]
            if self.cfg.fleet:
                tasks.append(tg.create_task(guard(self._fleet(client)), name="mqtt-fleet"))
            stopping = tg.create_task(stop.wait(), name="mqtt-stop")
            lost = tg.create_task(failed.wait(), name="mqtt-lost")
            await asyncio.wait([stopping, lost], return_when=asyncio.FIRST_COMPLETED)
            for t in [*tasks, stopping, lost]:
                t.cancel()
        if failure:
            raise failure[0]
        await self._goodbye(client)

    async def _goodbye(self, client: aiomqtt.Client) -> None:
        """On a clean stop: send queued events, then the retained "offline"."""
        with contextlib.suppress(aiomqtt.MqttError, OSError, TimeoutError):
            async with asyncio.timeout(2.0):
                await self._drain_events(client)
                await client.publish(
                    self.availability_topic, self._availability(False), 1, True, timeout=1.0
                )

    async def _subscribe(self, client: aiomqtt.Client, topics: list[str]) -> None:
        if not topics:
            return
        codes = await client.subscribe([(t, 0) for t in topics], timeout=5.0)
        for topic, code in zip(topics, codes, strict=False):
            value = code if isinstance(code, int) else int(getattr(code, "value", 0x80))
            if value >= 0x80:  # refused: logged once per session, not retried until reconnect
                self.counters["subscriptions_refused"] += 1
                self._log.warning("MQTT broker refused subscription to %s (code %d)", topic, value)
            self._subscribed.add(topic)

    async def _acl_check(self) -> None:
        try:
            await asyncio.wait_for(self._echo.wait(), self.cfg.acl_check_s)
        except TimeoutError:
            self.counters["publish_not_confirmed"] += 1
            self._log.warning(
                "MQTT broker did not deliver our own %s back within %.1f s: it is probably "
                "refusing our publications (ACL for user %r?)",
                self.availability_topic,
                self.cfg.acl_check_s,
                self.cfg.username,
            )

    # -- loops -------------------------------------------------------------------------------------
    async def _receive(self, client: aiomqtt.Client) -> None:
        prefix = self.cfg.fleet_prefix
        async for msg in client.messages:
            topic = str(msg.topic)
            if topic == self.availability_topic:
                if msg.payload == self._online:
                    self._echo.set()
                continue
            if not topic.startswith(prefix + "/"):
                continue
            self.counters["fleet_received"] += 1
            payload = msg.payload if isinstance(msg.payload, bytes) else str(msg.payload).encode()
            now = time.time()
            rep = decode_report(
                topic,
                payload,
                prefix,
                self.ident,
                now,
                self.cfg.fleet_max_age_s,
                self.cfg.fleet_future_tolerance_s,
            )
            if isinstance(rep, str):
                self.rejected[rep] += 1
            elif self._on_report is not None:
                self._on_report(rep, max(0.0, now - rep.t_unix_s))

    async def _publish_status(self, client: aiomqtt.Client) -> None:
        period = 1.0 / self.cfg.status_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            next_t += period
            now = loop.time()
            if next_t < now:  # a slow broker made us late: skip, never burst
                self.counters["status_skipped"] += int((now - next_t) // period) + 1
                next_t = now + period
            await asyncio.sleep(next_t - now)
            doc = self._status()
            if doc is None:
                continue
            self._status_seq += 1
            doc["seq"] = self._status_seq
            await client.publish(self.status_topic, _json(doc), 0, timeout=2.0)
            self.counters["status_published"] += 1

    async def _drain_events(self, client: aiomqtt.Client) -> None:
        """Publish queued events in order, one in flight at a time. The in-flight publish is
        shielded: a stop that cancels this loop lets it finish (and `_goodbye` waits for it)
        instead of sending the same event twice."""
        while self._events:
            if self._inflight is None or self._inflight.done():
                doc = self._events[0]
                self._inflight = asyncio.ensure_future(
                    client.publish(self.events_topic, _json(doc), 1, timeout=5.0)
                )
                self._inflight.add_done_callback(self._event_sent)
            await asyncio.shield(self._inflight)

    def _event_sent(self, fut: asyncio.Future[None]) -> None:
        if not fut.cancelled() and fut.exception() is None:
            self._events.popleft()
            self.counters["events_published"] += 1

    async def _publish_events(self, client: aiomqtt.Client) -> None:
        while True:
            await self._events_ready.wait()
            self._events_ready.clear()
            await self._drain_events(client)

    async def _follow_cells(self, client: aiomqtt.Client, rep: FleetReport) -> None:
        """Subscribe to the cell block around our position; drop cells we have left."""
        c = self.cfg
        wanted = set(subscriptions(c.fleet_prefix, rep.lat_deg, rep.lon_deg, c.geohash_precision))
        fleet = {t for t in self._subscribed if t.startswith(c.fleet_prefix + "/")}
        gone = sorted(fleet - wanted)
        if gone:
            await client.unsubscribe(gone, timeout=5.0)
            self._subscribed.difference_update(gone)
        await self._subscribe(client, sorted(wanted - self._subscribed))

    async def _fleet(self, client: aiomqtt.Client) -> None:
        c = self.cfg
        period = 1.0 / c.fleet_publish_hz
        while True:
            rep = self._own_report() if self._own_report is not None else None
            if rep is not None:
                await self._follow_cells(client, rep)
                topic = report_topic(
                    c.fleet_prefix, rep.lat_deg, rep.lon_deg, c.geohash_precision, self.ident
                )
                await client.publish(topic, encode_report(rep), 0, timeout=2.0)
                self.counters["fleet_published"] += 1
            await asyncio.sleep(period)
