"""MAVSDK backend: the vehicle link through `mavsdk` 4.x instead of raw pymavlink sockets.

`MavsdkTransport` implements the same transport seam as UDP or serial, so the daemon,
core and logs are unchanged: what MAVSDK's telemetry and transponder plugins deliver is
re-encoded as the MAVLink messages the decoder validates (LOCAL_POSITION_NED,
GPS_GLOBAL_ORIGIN, HEARTBEAT, EXTENDED_SYS_STATE, ADSB_VEHICLE), and what the core sends is
mapped onto MAVSDK: velocity setpoints → `offboard.set_velocity_ned`, an OFFBOARD request
→ `offboard.start()`, a HOLD request → `offboard.stop()`. Heartbeats come from MAVSDK
itself; STATUSTEXT and COLLISION are not sent on this backend (counted as dropped).

MAVSDK re-sends the last offboard setpoint every 50 ms on its own, which would hide a dead
controller from PX4's offboard-loss failsafe. A watchdog thread (not the event loop, so it
works when the loop is stuck) stops offboard when no setpoint has come from the control
tick for `stale_setpoint_s`; MAVSDK then stops sending and PX4 holds.

What the transponder plugin does not carry, and how it is compensated: no validity flags
(coordinates are taken as valid when finite and not 0/0; velocity when the horizontal speed
is non-zero), no `tslc` (reports are taken as current: their staleness is invisible, as with
sub-second ADS-B latency; the bound's accuracy term has to cover it).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable
from typing import Any

from pymavlink.dialects.v20 import common as M

from companion.config import LinkConfig
from companion.errors import TransportError, VehicleCommandError
from companion.link import px4
from companion.link.transport import QueuedTransport


def mavsdk_url(url: str) -> str:
    """pymavlink style 'udpin:HOST:PORT' → MAVSDK 'udpin://HOST:PORT' (serial passes through)."""
    kind, sep, rest = url.partition(":")
    if kind in ("udpin", "udpout", "tcp") and sep:
        return f"{'tcpout' if kind == 'tcp' else kind}://{rest}"
    if url.startswith("/dev/"):
        dev, _, baud = url.partition(",")
        return f"serial://{dev}:{baud or 57600}"
    return url


_MODE = {  # MAVSDK FlightMode name → PX4 (main, sub)
    "OFFBOARD": px4.Mode.OFFBOARD.value,
    "HOLD": px4.Mode.HOLD.value,
    "TAKEOFF": px4.Mode.TAKEOFF.value,
    "LAND": px4.Mode.LAND.value,
    "RETURN_TO_LAUNCH": (px4.MAIN_AUTO, px4.SUB_AUTO_RTL),
    "MISSION": (px4.MAIN_AUTO, px4.SUB_AUTO_MISSION),
    "POSCTL": px4.Mode.POSCTL.value,
    "ALTCTL": (px4.MAIN_ALTCTL, 0),
    "MANUAL": (px4.MAIN_MANUAL, 0),
}
_LANDED = {
    "ON_GROUND": M.MAV_LANDED_STATE_ON_GROUND,
    "IN_AIR": M.MAV_LANDED_STATE_IN_AIR,
    "TAKING_OFF": M.MAV_LANDED_STATE_TAKEOFF,
    "LANDING": M.MAV_LANDED_STATE_LANDING,
}


class MavsdkTransport(QueuedTransport):
    stream = False

    def __init__(
        self, link: LinkConfig, stale_setpoint_s: float = 0.25, logger: logging.Logger | None = None
    ) -> None:
        super().__init__()
        self.link = link
        self.stale_setpoint_s = stale_setpoint_s
        self._log = logger or logging.getLogger(__name__)
        self._enc = M.MAVLink(None, srcSystem=link.vehicle_sysid, srcComponent=link.vehicle_compid)
        self._dec = M.MAVLink(None)
        self._dec.robust_parsing = True
        self._stack = contextlib.AsyncExitStack()
        self._armed = False
        self._mode = (3, 0)
        self._last_setpoint = -math.inf
        self._offboard_active = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self.dropped_out: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.watchdog_stops = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._commands: set[asyncio.Future[str]] = set()

    # -- lifecycle --------------------------------------------------------------------------
    async def open(self, timeout_s: float = 15.0) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
        from mavsdk.asyncio.plugins.transponder import TransponderAsync

        self._loop = asyncio.get_running_loop()
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = await self._stack.enter_async_context(Mavsdk(cfg))
        await self._mavsdk.add_any_connection(mavsdk_url(self.link.vehicle))
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            await self._stack.aclose()
            raise TransportError(
                f"no autopilot answered on {self.link.vehicle} within {timeout_s:.0f} s"
            )
        self._tel = TelemetryAsync(system)
        self._off = OffboardAsync(system)
        self._trans = TransponderAsync(system)
        tg = await self._stack.enter_async_context(asyncio.TaskGroup())
        self._tasks = [
            tg.create_task(
                self._pump(self._tel.subscribe_position_velocity_ned(), self._position),
                name="mavsdk-position",
            ),
            tg.create_task(
                self._pump(self._tel.subscribe_armed(), self._armed_cb), name="mavsdk-armed"
            ),
            tg.create_task(
                self._pump(self._tel.subscribe_flight_mode(), self._mode_cb), name="mavsdk-mode"
            ),
            tg.create_task(
                self._pump(self._tel.subscribe_landed_state(), self._landed_cb),
                name="mavsdk-landed",
            ),
            tg.create_task(
                self._pump(self._trans.subscribe_transponder(), self._adsb),
                name="mavsdk-transponder",
            ),
            tg.create_task(self._origin(), name="mavsdk-origin"),
        ]
        self._watchdog = threading.Thread(target=self._watch, name="mavsdk-watchdog", daemon=True)
        self._watchdog.start()

    def close(self) -> None:
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(1.0)
        for t in getattr(self, "_tasks", []):
            t.cancel()

    async def aclose(self) -> None:
        """Let commands in flight (the HOLD request at shutdown) finish, then close MAVSDK:
        a blocking MAVSDK call left running past `destroy()` never returns."""
        if self._commands:
            await asyncio.wait(self._commands, timeout=5.0)
        self.close()
        await self._stack.aclose()

    # -- telemetry → MAVLink ----------------------------------------------------------------
    async def _pump(self, gen: AsyncIterator[Any], handle: Callable[[Any], None]) -> None:
        async for item in gen:
            handle(item)

    def _emit(self, msg: Any) -> None:
        self._put(bytes(msg.pack(self._enc)))

    def _ms(self) -> int:
        return int(time.monotonic() * 1000) & 0xFFFFFFFF

    def _position(self, pv: Any) -> None:
        p, v = pv.position, pv.velocity
        self._emit(
            self._enc.local_position_ned_encode(
                self._ms(), p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s
            )
        )

    def _heartbeat(self) -> None:
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            M.MAV_MODE_FLAG_SAFETY_ARMED if self._armed else 0
        )
        main, sub = self._mode
        self._emit(
            self._enc.heartbeat_encode(
                M.MAV_TYPE_QUADROTOR,
                M.MAV_AUTOPILOT_PX4,
                base,
                px4.pack(main, sub),
                M.MAV_STATE_ACTIVE,
            )
        )

    def _armed_cb(self, armed: bool) -> None:
        self._armed = bool(armed)
        self._heartbeat()

    def _mode_cb(self, mode: Any) -> None:
        self._mode = _MODE.get(getattr(mode, "name", str(mode)), px4.Mode.POSCTL.value)
        with self._lock:
            if self._mode[0] != px4.MAIN_OFFBOARD:
                self._offboard_active = False
        self._heartbeat()

    def _landed_cb(self, state: Any) -> None:
        landed = _LANDED.get(getattr(state, "name", ""), M.MAV_LANDED_STATE_UNDEFINED)
        self._emit(self._enc.extended_sys_state_encode(M.MAV_VTOL_STATE_MC, landed))

    async def _origin(self) -> None:
        """Ask for the EKF origin every 2 s until it is known, then every 30 s. MAVSDK's
        callback form is used: a blocking request would hold an executor thread (and the
        interpreter's exit) while the vehicle does not answer."""
        loop = asyncio.get_running_loop()
        self._have_origin = False

        def done(result: Any, o: Any, _ud: Any) -> None:
            loop.call_soon_threadsafe(self._origin_cb, getattr(result, "name", str(result)), o)

        while True:
            self._tel._plugin.get_gps_global_origin_async(done)
            await asyncio.sleep(30.0 if self._have_origin else 2.0)

    def _origin_cb(self, result: str, o: Any) -> None:
        if result != "SUCCESS":
            self.errors[f"gps_global_origin: {result}"] += 1
            return
        self._have_origin = True
        self._emit(
            self._enc.gps_global_origin_encode(
                round(o.latitude_deg * 1e7),
                round(o.longitude_deg * 1e7),
                round(o.altitude_m * 1000),
                0,
            )
        )

    def _adsb(self, a: Any) -> None:
        lat, lon, alt = a.latitude_deg, a.longitude_deg, a.absolute_altitude_m
        flags = 0
        if all(math.isfinite(x) for x in (lat, lon, alt)) and (lat, lon) != (0.0, 0.0):
            flags |= M.ADSB_FLAGS_VALID_COORDS | M.ADSB_FLAGS_VALID_ALTITUDE
        if math.isfinite(a.horizontal_velocity_m_s) and a.horizontal_velocity_m_s > 0.0:
            flags |= M.ADSB_FLAGS_VALID_HEADING | M.ADSB_FLAGS_VALID_VELOCITY
            flags |= M.ADSB_FLAGS_VERTICAL_VELOCITY_VALID
        alt_type = 0 if getattr(a.altitude_type, "name", "") == "PRESSURE_QNH" else 1
        self._emit(
            self._enc.adsb_vehicle_encode(
                int(a.icao_address),
                round(lat * 1e7) if math.isfinite(lat) else 0,
                round(lon * 1e7) if math.isfinite(lon) else 0,
                alt_type,
                round(alt * 1000) if math.isfinite(alt) else 0,
                round(a.heading_deg * 100) % 36000,
                min(round(a.horizontal_velocity_m_s * 100), 65535),
                round(a.vertical_velocity_m_s * 100),
                a.callsign.encode()[:9].ljust(9, b"\0"),
                int(getattr(a.emitter_type, "value", 0)),
                0,
                flags,
                int(a.squawk),
            )
        )

    # -- core → MAVSDK ----------------------------------------------------------------------
    def send(self, data: bytes) -> None:
        for msg in self._dec.parse_buffer(data) or []:
            kind = msg.get_type()
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                self._setpoint(msg.vx, msg.vy, msg.vz)
            elif kind == "COMMAND_LONG" and msg.command == M.MAV_CMD_DO_SET_MODE:
                mode = px4.Mode.from_custom(int(msg.param2), int(msg.param3))
                if mode is px4.Mode.OFFBOARD:
                    self._run(self._off._plugin.start_async, "offboard.start()", active=True)
                elif mode is px4.Mode.HOLD:
                    self._run(self._off._plugin.stop_async, "offboard.stop()", active=False)
            elif kind != "HEARTBEAT":
                self.dropped_out[kind] += 1  # STATUSTEXT, COLLISION: not on this backend

    def _setpoint(self, vn: float, ve: float, vd: float) -> None:
        from mavsdk.plugins.offboard import VelocityNedYaw

        yaw = math.degrees(math.atan2(ve, vn)) if math.hypot(vn, ve) > 0.5 else 0.0
        self._off._plugin.set_velocity_ned(VelocityNedYaw(vn, ve, vd, yaw))
        with self._lock:
            self._last_setpoint = time.monotonic()

    def _run(self, call_async: Callable[..., None], what: str, active: bool) -> None:
        """Start a MAVSDK command with its callback form (no thread blocks on the answer)."""
        assert self._loop is not None
        loop = self._loop
        fut: asyncio.Future[str] = loop.create_future()

        def settle(name: str) -> None:
            if not fut.done():
                fut.set_result(name)

        def done(result: Any, _ud: Any) -> None:
            loop.call_soon_threadsafe(settle, getattr(result, "name", str(result)))

        def finished(f: asyncio.Future[str]) -> None:
            self._commands.discard(f)
            if f.cancelled():
                return
            if f.result() != "SUCCESS":  # OffboardResult code, e.g. NO_SETPOINT_SET
                err = VehicleCommandError(what, f.result())
                self.errors[str(err)] += 1
                self._log.warning("%s", err)
                return
            with self._lock:
                self._offboard_active = active

        self._commands.add(fut)
        fut.add_done_callback(finished)
        call_async(done)

    def _watch(self) -> None:
        while not self._stop.wait(0.05):
            with self._lock:
                stale = (
                    self._offboard_active
                    and time.monotonic() - self._last_setpoint > self.stale_setpoint_s
                )
            if stale:
                self._log.warning(
                    "no setpoint from the control tick for %.2f s: stopping offboard so "
                    "MAVSDK stops re-sending",
                    self.stale_setpoint_s,
                )
                try:
                    self._off._plugin.stop()
                except Exception as exc:  # the stop itself failed; keep trying
                    self.errors[f"watchdog offboard.stop(): {exc}"] += 1
                    continue
                with self._lock:
                    self._offboard_active = False
                self.watchdog_stops += 1


@contextlib.asynccontextmanager
async def open_mavsdk(link: LinkConfig) -> AsyncIterator[MavsdkTransport]:
    tr = MavsdkTransport(link)
    await tr.open()
    try:
        yield tr
    finally:
        await tr.aclose()
