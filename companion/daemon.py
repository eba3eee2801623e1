"""`companion run`: the asyncio daemon around `CompanionCore` (docs/design.md §2).

`Daemon` is an async context manager owning a TaskGroup of named loops: `receive-vehicle`,
`receive-upstream` (filter mode), `heartbeat`, `control-tick`, `status` (and `mqtt`). The
tick runs on the loop's monotonic clock at `daemon.tick_hz`; a late tick skips the slots it
missed (counted as overruns, never run in a burst). The tick never waits on I/O: sends are
non-blocking datagram writes and log records go to the bounded queues of a
`FlightRecorder`, whose own thread writes them (a full disk suspends the log, never the
flight). Under systemd (`$NOTIFY_SOCKET`) the control tick itself feeds the watchdog.
On exit (or SIGINT/SIGTERM) the last tick finishes, a zero-velocity setpoint is sent if the
companion was commanding (and HOLD requested if it had asked for offboard), logs close.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from companion.config import CompanionConfig, redacted
from companion.fleet.feed import FleetReport
from companion.fleet.mqtt import MqttLink, status_document
from companion.link.codec import SEVERITY_NOTICE, Decoder, VehicleStatus
from companion.logs.flightlog import FlightRecorder, RecorderSettings
from companion.logs.record import TickEvent, TickRecord

if TYPE_CHECKING:
    from companion.logs.liveview import LiveView
from companion.link.signing import SigningClock, read_signing_key, wall_timestamp
from companion.link.transport import Transport, open_transport
from companion.runtime import CompanionCore, mode_name
from companion.service import SystemdNotifier

_UNPINNED = "datagram from an address other than the pinned peer"


@dataclass
class _LinkWatch:
    """What an operator needs to hear, one line per change, at 1 Hz outside the tick: the
    vehicle found (autopilot, system id) or not after `_SILENT_VEHICLE_S` (and every
    `_SILENT_REPEAT_S` after), silent and back, armed, its mode, the origin, the mode asked
    for, the first report of each traffic source, each new and lost track with its range,
    commanding a vehicle that does not follow, and why it cannot command."""

    url: str
    log: logging.Logger
    sysid: int = 1
    said: set[str] = field(default_factory=set)
    reason: str | None = None  # why it last could not command ("": it could)
    silent_said_s: float = -math.inf
    armed: bool | None = None
    mode: str = ""
    lost_vehicle: bool = False
    asked_s: float = -math.inf
    sources: set[str] = field(default_factory=set)
    tracks: dict[str, float] = field(default_factory=dict)  # id → last range, m
    ignored_since_s: float | None = None

    def _once(self, key: str, level: int, msg: str, *args: object) -> None:
        if key not in self.said:
            self.said.add(key)
            self.log.log(level, msg, *args)

    def check(self, core: CompanionCore, t_s: float) -> None:
        st = core.status
        if st is None:
            if t_s >= _SILENT_VEHICLE_S and t_s - self.silent_said_s >= _SILENT_REPEAT_S:
                self.silent_said_s = t_s
                msg = "no HEARTBEAT from the vehicle at %s after %.0f s: check link.vehicle"
                self.log.warning(msg, self.url, t_s)
        else:
            self._vehicle(core, st, t_s)
        if core.placement.frame is not None:
            self._once("origin", logging.INFO, "NED origin received")
        self._traffic(core)
        if core.ticks and core.not_ready_reason != self.reason:
            self.reason = core.not_ready_reason
            if self.reason:
                self.log.info("not ready: %s", self.reason)
            else:
                self.log.info("ready")

    def _vehicle(self, core: CompanionCore, st: VehicleStatus, t_s: float) -> None:
        name = "ArduPilot" if st.ardupilot else "PX4"
        self._once(
            "vehicle", logging.INFO, "vehicle found at %s: %s, system %d, MAV_TYPE %d",
            self.url, name, self.sysid, st.vehicle_type,
        )  # fmt: skip
        silent = t_s - st.t_s > _SILENT_VEHICLE_S
        if silent != self.lost_vehicle:
            self.lost_vehicle = silent
            if silent:
                self.log.warning("vehicle silent for %.0f s", t_s - st.t_s)
            else:
                self.log.info("vehicle heard again")
        if st.armed != self.armed:
            self.armed = st.armed
            self.log.info("vehicle %s", "armed" if st.armed else "disarmed")
        mode = mode_name(st)
        if mode != self.mode:
            self.mode = mode
            self.log.info("vehicle mode: %s", mode)
        if core.offboard_requested_s != self.asked_s:
            self.asked_s = core.offboard_requested_s
            self.log.info("asked the vehicle for %s", "GUIDED" if st.ardupilot else "OFFBOARD")
        following = st.offboard or not core.commanding
        if following:
            self.ignored_since_s = None
        elif self.ignored_since_s is None:
            self.ignored_since_s = t_s
        elif t_s - self.ignored_since_s >= _IGNORED_S:
            self.ignored_since_s = math.inf  # said once per episode
            wanted = "GUIDED" if st.ardupilot else "OFFBOARD"
            hint = (
                f"the takeover's {wanted} was not accepted"
                if core.takeover is not None
                else f"select {wanted} (or set daemon.request_offboard = true)"
            )
            self.log.warning(
                "commanding, but the vehicle stays in %s and ignores the setpoints: %s",
                mode, hint,
            )  # fmt: skip

    def _traffic(self, core: CompanionCore) -> None:
        ids, ranges = core.last_tracks()
        now = dict(zip(ids, ranges, strict=True))
        for ident, rng in now.items():
            if ident in self.tracks:
                continue
            source = core.bank.source_of(ident)
            if source not in self.sources:
                self.sources.add(source)
                self.log.info("traffic: first %s report (%s)", source, ident)
            self.log.info("track %s (%s) at %.0f m", ident, source, rng)
        for ident, rng in self.tracks.items():
            if ident not in now:
                self.log.info("track %s lost (last at %.0f m)", ident, rng)
        self.tracks = now


_SILENT_VEHICLE_S = 5.0
_SILENT_REPEAT_S = 30.0
_IGNORED_S = 3.0  # commanding this long with the vehicle in another mode: said


class Daemon:
    def __init__(
        self,
        cfg: CompanionConfig,
        out_dir: Path | None = None,
        vehicle: Transport | None = None,
        upstream: Transport | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.cfg = cfg
        self.out_dir = out_dir or Path(cfg.daemon.log_dir)
        self._log = logger or logging.getLogger(__name__)
        link = cfg.link
        key = read_signing_key(Path(link.signing_key_file)) if link.signing_key_file else None
        store = link.signing_timestamp_file or str(Path(cfg.daemon.log_dir) / "signing-timestamp")
        self._signing_clock = SigningClock(Path(store)) if key is not None else None
        start_ts = self._signing_clock.start() if self._signing_clock is not None else 0
        self.core = CompanionCore(cfg, self._log, key, start_ts)
        self.stopped_by: signal.Signals | None = None  # the signal that stopped it, if one did
        self._watch = _LinkWatch(cfg.link.vehicle, self._log, cfg.link.vehicle_sysid)
        self._vehicle = vehicle
        self._upstream = upstream
        self._stack = contextlib.AsyncExitStack()
        self._stop = asyncio.Event()
        self._mqtt_stop = asyncio.Event()  # set after the shutdown events are queued
        self._tasks: list[asyncio.Task[None]] = []
        self.log: FlightRecorder | None = None
        self.watchdog = SystemdNotifier.from_environment(self._log)
        self.overruns = 0
        self._t0 = 0.0
        self._unix0_us = 0  # .tlog stamps = this + companion clock, so replay recovers t_rx
        self._last_record: TickRecord | None = None
        self.mqtt: MqttLink | None = None
        self.liveview: LiveView | None = None
        if cfg.mqtt.enabled:
            self.mqtt = MqttLink(
                cfg.mqtt,
                cfg.mqtt_id,
                self._status_document,
                self._own_report if cfg.mqtt.fleet else None,
                self._fleet_report if cfg.mqtt.fleet else None,
                logger=self._log.getChild("mqtt"),
            )

    # -- lifecycle --------------------------------------------------------------------------
    async def __aenter__(self) -> Daemon:
        loop = asyncio.get_running_loop()
        self._t0 = loop.time()
        try:
            if self._vehicle is None and self.cfg.link.backend == "mavsdk":
                from companion.link.mavsdk_backend import open_mavsdk

                self._vehicle = await self._stack.enter_async_context(open_mavsdk(self.cfg.link))
            elif self._vehicle is None:
                self._vehicle = await self._stack.enter_async_context(
                    open_transport(self.cfg.link.vehicle, self.cfg.link.peer_timeout_s)
                )
            if (
                self._upstream is None
                and self.cfg.daemon.mode == "filter"
                and self.cfg.link.upstream
            ):
                self._upstream = await self._stack.enter_async_context(
                    open_transport(self.cfg.link.upstream, self.cfg.link.peer_timeout_s)
                )
            self.core.set_stream_links(
                self._vehicle.stream, self._upstream is not None and self._upstream.stream
            )
            stamp = time.strftime("%Y%m%d-%H%M%S")
            self._unix0_us = time.time_ns() // 1000 - round(self._now() * 1e6)
            self.core.set_utc_offset(self._unix0_us * 1e-6)
            d = self.cfg.daemon
            self.log = FlightRecorder(
                self.out_dir,
                f"companion-{stamp}",
                {"config": redacted(self.cfg), "clock_unix0_us": self._unix0_us},
                RecorderSettings(
                    max_part_bytes=int(d.log_max_mb * 1e6),
                    keep_parts=d.log_keep,
                    min_free_bytes=int(d.log_min_free_mb * 1e6),
                    retry_s=d.log_retry_s,
                    compress=d.log_compress,
                ),
                logger=self._log.getChild("log"),
            )
            self.log.start()
            if self.cfg.liveview.enabled:
                from companion.logs.liveview import LiveView

                self.liveview = LiveView(
                    self.cfg.liveview, self.cfg.barrier.r_h_m, self._log.getChild("liveview")
                )
                self._stack.callback(self.liveview.close)
            tg = await self._stack.enter_async_context(asyncio.TaskGroup())
        except BaseException:
            await self._stack.aclose()
            if self.log is not None:
                self.log.close({"startup_failed": True})
            raise
        self._tasks = [
            tg.create_task(
                self._receive(self._vehicle, self.core.handle_vehicle, self.core.decoder),
                name="receive-vehicle",
            ),
            tg.create_task(self._heartbeat(), name="heartbeat"),
            tg.create_task(self._control(), name="control-tick"),
            tg.create_task(self._status(), name="status"),
        ]
        if self.mqtt is not None:
            self._tasks.append(tg.create_task(self.mqtt.run(self._mqtt_stop), name="mqtt"))
        if self.liveview is not None:
            self._tasks.append(tg.create_task(self._live(self.liveview), name="liveview"))
        if self._upstream is not None:
            self._tasks.append(
                tg.create_task(
                    self._receive(
                        self._upstream, self.core.handle_upstream, self.core.upstream_decoder
                    ),
                    name="receive-upstream",
                )
            )
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self._on_signal, sig)
        self._log.info(
            "companion running: vehicle %s, mode %s, %.0f Hz, MAVLink signing %s",
            self.cfg.link.vehicle,
            self.cfg.daemon.mode,
            self.cfg.daemon.tick_hz,
            f"on (link id {self.cfg.link.signing_link_id})" if self.core.signing else "off",
        )
        return self

    def stop(self) -> None:
        self._stop.set()

    def _on_signal(self, sig: signal.Signals) -> None:
        self.stopped_by = sig
        self._stop.set()

    async def wait(self) -> None:
        await self._stop.wait()

    async def __aexit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stop.set()
        control = next((t for t in self._tasks if t.get_name() == "control-tick"), None)
        if control is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await asyncio.wait_for(asyncio.shield(control), 1.0)
        t = self._now()
        for pkt in self.core.shutdown(t):
            self._send(pkt)
        self._publish_events(self.core.take_events(), t)
        self._mqtt_stop.set()
        mqtt = next((t for t in self._tasks if t.get_name() == "mqtt"), None)
        if mqtt is not None:  # it sees the stop: sends queued events and "offline", disconnects
            with contextlib.suppress(asyncio.CancelledError, TimeoutError):
                await asyncio.wait_for(asyncio.shield(mqtt), 3.0)
        for task in self._tasks:
            task.cancel()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(sig)
        await self._stack.aclose()  # waits for the tasks, closes the links
        self.watchdog.notify("STOPPING=1")
        self.watchdog.close()
        if self.log is not None:
            counters = self.core.counters() | {"tick_overruns": self.overruns}
            if self.mqtt is not None:
                counters["mqtt"] = dict(self.mqtt.counters)
                counters["rejected_mqtt"] = dict(self.mqtt.rejected)
            self.log.close(counters)
        if self.core.status is None:
            self._log.warning(
                "no HEARTBEAT ever came from the vehicle at %s", self.cfg.link.vehicle
            )
        self._log.info(
            "companion stopped after %d ticks (%d overruns)", self.core.ticks, self.overruns
        )

    # -- loops ------------------------------------------------------------------------------
    def _now(self) -> float:
        return asyncio.get_running_loop().time() - self._t0

    def _send(self, pkt: bytes) -> None:
        assert self._vehicle is not None
        self._vehicle.send(pkt)
        if self.log is not None:
            self.log.raw(self._unix0_us + round(self._now() * 1e6), pkt)

    async def _receive(
        self, tr: Transport, handler: Callable[[bytes, float], bool], decoder: Decoder
    ) -> None:
        """Admit, decode, pin. The flight log keeps the frames the decoder accepted (what a
        replay must see), not datagrams refused by address, CRC or signature."""
        while True:
            data, source = await tr.recv()
            now = self._now()
            if not tr.admits(source, now):
                decoder.rejected[_UNPINNED] += 1
                continue
            if handler(data, now):
                tr.pin(source, now)
            if decoder.frames and self.log is not None:
                self.log.raw(self._unix0_us + round(now * 1e6), b"".join(decoder.frames))

    async def _heartbeat(self) -> None:
        """Heartbeats; with signing, the signing timestamp follows the wall clock and its
        reservation is kept ahead (see `companion.link.signing`), outside the tick."""
        period = 1.0 / self.cfg.daemon.heartbeat_hz
        clock, st = self._signing_clock, self.core.signing
        warned = False
        while not self._stop.is_set():
            if clock is not None and st is not None:
                st.timestamp = max(st.timestamp, wall_timestamp())
                if not clock.reserve(st.timestamp) and not warned:
                    warned = True
                    self._log.warning(
                        "cannot write the signing timestamp to %s: a restart may reuse "
                        "timestamps until the wall clock passes them",
                        clock.store,
                    )
            for pkt in self.core.housekeeping(self._now()):
                self._send(pkt)
            self._watch.check(self.core, self._now())
            await asyncio.sleep(period)

    async def _control(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.cfg.daemon.tick_hz
        start = loop.time()
        k = 0
        while not self._stop.is_set():
            k += 1
            deadline = start + k * period
            delay = deadline - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            late = loop.time() - deadline
            if late >= period:
                missed = int(late // period)
                self.overruns += missed
                k += missed
            t = self._now()
            out = self.core.tick(t, jitter_ms=late * 1e3)
            for pkt in out.packets:
                self._send(pkt)
            if self.log is not None:
                self.log.tick(time.time_ns(), out.record)
            self.watchdog.tick_done(loop.time())
            self._last_record = out.record
            self._publish_events(out.record["events"], t)

    def _publish_events(self, events: list[TickEvent], t_s: float) -> None:
        for ev in events:  # rare (episodes start and stop): one line each for the operator
            self._log.info(
                "t = %.1f s: %s%s", t_s, ev["kind"], f" ({ev['detail']})" * bool(ev["detail"])
            )
            if self.mqtt is not None:
                self.mqtt.event(ev["kind"], ev["detail"], t_s)

    # -- MQTT sources and sink (called on the event loop, outside the tick) ---------------------
    def _status_document(self) -> dict[str, Any] | None:
        rec = self._last_record
        if rec is None:
            return None
        st = self.core.status
        extra = {
            "mode": self.cfg.daemon.mode,
            "armed": None if st is None else st.armed,
            "offboard": None if st is None else st.offboard,
            "ticks": self.core.ticks,
            "overruns": self.overruns,
        }
        return status_document(self.cfg.mqtt_id, rec, extra)

    def _own_report(self) -> FleetReport | None:
        own = self.core.own_geodetic()
        if own is None:
            return None
        lat, lon, alt, v, t_s = own
        if self._now() - t_s > self.cfg.daemon.own_state_timeout_s:
            return None
        return FleetReport(
            self.cfg.mqtt_id,
            (self._unix0_us + t_s * 1e6) * 1e-6,
            lat,
            lon,
            alt,
            (float(v[0]), float(v[1]), float(v[2])),
            self.cfg.mqtt.fleet_accuracy_m,
        )

    def _fleet_report(self, rep: FleetReport, age_s: float) -> None:
        self.core.handle_fleet(rep, self._now(), age_s)

    async def _live(self, view: LiveView) -> None:
        """The newest tick record to the live view at its rate, between ticks."""
        period = 1.0 / self.cfg.liveview.rate_hz
        last: TickRecord | None = None
        while not self._stop.is_set():
            await asyncio.sleep(period)
            rec = self._last_record
            if rec is not None and rec is not last:
                view.publish(rec, self._unix0_us * 1000 + round(float(rec["t_s"]) * 1e9))
                last = rec

    async def _status(self) -> None:
        period = 1.0 / self.cfg.daemon.status_hz
        refused = {"unsigned or badly signed frame": 0, _UNPINNED: 0}
        while not self._stop.is_set():
            await asyncio.sleep(period)
            c = self.core
            self._log.debug(  # each second: `-v`; the operator's lines are the events
                "ticks %d, commanding %s%s, tracks %d, overruns %d",
                c.ticks,
                c.commanding,
                f" ({c.not_ready_reason})" if c.not_ready_reason else "",
                c.bank.n_tracks(),
                self.overruns,
            )
            note = self.log.notice() if self.log is not None else None
            if note is not None:
                self.core.notices.push(SEVERITY_NOTICE, note)
            for reason, before in refused.items():
                now = c.decoder.rejected[reason] + c.upstream_decoder.rejected[reason]
                if now > before:
                    hint = " (wrong signing key?)" if "signed" in reason else ""
                    self._log.warning("refused %d frames: %s%s", now - before, reason, hint)
                refused[reason] = now


async def run_daemon(
    cfg: CompanionConfig, out_dir: Path | None = None, duration_s: float | None = None
) -> Daemon:
    """Run until SIGINT/SIGTERM (or `duration_s`); returns the stopped daemon for its counters."""
    async with Daemon(cfg, out_dir) as daemon:
        if duration_s is None:
            await daemon.wait()
        else:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(daemon.wait(), duration_s)
    return daemon
