"""MAVLink 2 message signing: the key file, the timestamp and its store (docs/design.md §5).

A signed frame carries a 48-bit timestamp in units of 10 µs since 2015-01-01 00:00 UTC;
a receiver refuses a stream whose timestamp goes backwards, and a new stream more than a
minute behind its own (both ends need clocks within a minute: GPS time, as ArduPilot
uses). So a signer's timestamps must never repeat,
across restarts too: `SigningClock` starts at max(wall clock, the stored reservation) and
keeps a reservation ten seconds ahead in its store file (only a few seconds, so ours never
runs far ahead of the peer's clock), so a restart after a crash, or on a computer without a
real-time clock whose wall clock went back, still continues above every timestamp sent.
Key material never leaves this module except into pymavlink's signing state.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from companion.errors import ConfigError

EPOCH_2015_UNIX_S = 1_420_070_400
UNITS_PER_S = 100_000  # 10 µs
_RESERVE_S = 10.0


def read_signing_key(path: Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: 32 raw bytes or 64 hex characters.
    The error names the file, never its content."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read signing key {path}: {exc.strerror}") from exc
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode())
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == 32:
        return raw
    raise ConfigError(f"signing key {path} must be 32 raw bytes or 64 hex characters")


def wall_timestamp(unix_s: float | None = None) -> int:
    """The signing timestamp (10 µs units since 2015) of a wall-clock time (default: now)."""
    t = time.time() if unix_s is None else unix_s
    return max(0, int((t - EPOCH_2015_UNIX_S) * UNITS_PER_S))


class SigningClock:
    """The start timestamp of a signing link, and its store of reserved timestamps.

    `start()` gives the first timestamp to use and reserves `_RESERVE_S` ahead; `reserve(ts)`
    is called from time to time (never from the tick) with the timestamp in use and moves
    the reservation on when it comes within half of it. A store that cannot be written is
    reported by `reserve`'s return value (False) and never stops signing.
    """

    def __init__(self, store: Path | None) -> None:
        self.store = store
        self.reserved = 0
        self.write_errors = 0

    def _stored(self) -> int:
        if self.store is None:
            return 0
        try:
            return int(self.store.read_text().strip() or 0)
        except (OSError, ValueError):
            return 0

    def start(self) -> int:
        ts = max(wall_timestamp(), self._stored() + 1)
        self.reserve(ts, force=True)
        return ts

    def reserve(self, ts_in_use: int, force: bool = False) -> bool:
        """Keep the stored reservation `_RESERVE_S` ahead of `ts_in_use`; False if it failed."""
        margin = int(_RESERVE_S * UNITS_PER_S)
        if not force and self.reserved - ts_in_use > margin // 2:
            return True
        self.reserved = ts_in_use + margin
        if self.store is None:
            return True
        tmp = self.store.with_name(self.store.name + ".tmp")
        try:
            self.store.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(f"{self.reserved}\n")
            os.replace(tmp, self.store)
        except OSError:
            self.write_errors += 1
            return False
        return True
