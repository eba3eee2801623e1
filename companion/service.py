"""Running under systemd: the notify protocol and a watchdog fed by the control tick.

With `Type=notify` systemd passes `$NOTIFY_SOCKET` (a Unix datagram socket; a leading "@"
names an abstract one) and, with `WatchdogSec=`, `$WATCHDOG_USEC`. The daemon sends
`READY=1` after its first tick, `WATCHDOG=1` from the control tick at twice the rate the
watchdog asks for — so a control loop that stalls stops the pings and systemd restarts the
service — and `STOPPING=1` on exit. The protocol is a few lines; no library is needed.
Sends are non-blocking and their errors are counted, never raised: the tick never waits.
"""

from __future__ import annotations

import logging
import os
import socket


class SystemdNotifier:
    """sd_notify for one process; a no-op without `$NOTIFY_SOCKET`."""

    def __init__(
        self, address: str | None, watchdog_usec: int | None, logger: logging.Logger
    ) -> None:
        self._log = logger
        self._sock: socket.socket | None = None
        self._addr = ""
        self.errors = 0
        self.sent: dict[str, int] = {}
        self.period_s = watchdog_usec / 2e6 if watchdog_usec else None
        self._next_ping = -float("inf")
        self._ready = False
        if address:
            self._addr = "\0" + address[1:] if address.startswith("@") else address
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            sock.setblocking(False)
            self._sock = sock

    @staticmethod
    def from_environment(logger: logging.Logger) -> SystemdNotifier:
        """From `$NOTIFY_SOCKET` and `$WATCHDOG_USEC` (ignored when `$WATCHDOG_PID` names
        another process, as sd_notify does)."""
        usec = os.environ.get("WATCHDOG_USEC", "")
        pid = os.environ.get("WATCHDOG_PID", "")
        mine = not pid or pid == str(os.getpid())
        return SystemdNotifier(
            os.environ.get("NOTIFY_SOCKET"), int(usec) if usec.isdigit() and mine else None, logger
        )

    def notify(self, state: str) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(state.encode(), self._addr)
        except OSError as exc:
            self.errors += 1
            if self.errors == 1:
                self._log.warning("cannot notify systemd at %s: %s", self._addr, exc)
            return
        key = state.split("=")[0]
        self.sent[key] = self.sent.get(key, 0) + 1

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def tick_done(self, now_s: float) -> None:
        """Called by the control tick after each tick (monotonic time)."""
        if self._sock is None:
            return
        if not self._ready:
            self._ready = True
            self.notify("READY=1")
        if self.period_s is not None and now_s >= self._next_ping:
            self._next_ping = now_s + self.period_s
            self.notify("WATCHDOG=1")
