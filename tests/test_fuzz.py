"""Hostile MAVLink input: the companion never crashes, never sends a bad setpoint, and
counts every refusal by reason (bounded here; `companion fuzz` runs the long version)."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import load_config
from tests.conftest import ROOT
from tools.fuzz import Harness, run_fuzz

CFG = load_config(ROOT / "configs" / "companion.toml")
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
int32 = st.integers(-(2**31), 2**31 - 1)
uint32 = st.integers(0, 2**32 - 1)
uint16 = st.integers(0, 2**16 - 1)
int16 = st.integers(-(2**15), 2**15 - 1)
uint8 = st.integers(0, 255)


def _clean(h: Harness, datagrams: list[bytes], dt: float = 0.02) -> None:
    assert h.feed(datagrams, dt) == 0  # no bad setpoint; a crash would raise here
    assert h.core.commanding  # the healthy vehicle stream keeps it commanding


@pytest.mark.slow
@FUZZ
@given(st.lists(st.binary(max_size=400), min_size=1, max_size=20))
def test_random_bytes(datagrams: list[bytes]) -> None:
    h = Harness(CFG, 1)
    _clean(h, datagrams)


@FUZZ
@given(
    uint32, int32, int32, st.integers(0, 255), int32, uint16, uint16, int16, uint8, uint8, uint16
)
@pytest.mark.slow
def test_adsb_field_values(
    icao: int, lat: int, lon: int, alt_type: int, alt: int, hdg: int, hor: int, ver: int,
    emitter: int, tslc: int, flags: int,
) -> None:  # fmt: skip
    h = Harness(CFG, 2)
    msg = h.other.adsb_vehicle_encode(
        icao, lat, lon, alt_type, alt, hdg, hor, ver, b"X", emitter, tslc, flags, 0
    )
    before = sum(h.core.decoder.rejected.values()) + sum(h.core.bank.rejected.values())
    used = h.core.reports_used
    _clean(h, [bytes(msg.pack(h.other))])
    after = sum(h.core.decoder.rejected.values()) + sum(h.core.bank.rejected.values())
    bad = (
        icao in (0, CFG.traffic.own_icao)
        or icao > 0xFFFFFF
        or not (-900_000_000 <= lat <= 900_000_000 and -1_800_000_000 <= lon <= 1_800_000_000)
    )
    if bad:
        assert h.core.reports_used == used and after > before  # refused, and counted


@pytest.mark.slow
@FUZZ
@given(
    st.binary(max_size=20),
    uint8,
    uint16,
    uint16,
    int16,
    int32,
    int32,
    floats,
    floats,
    uint8,
    uint8,
    uint8,
    uint8,
    floats,
)
def test_remote_id_field_values(
    ident: bytes, status: int, direction: int, speed: int, climb: int, lat: int, lon: int,
    baro: float, geo: float, hor: int, ver: int, spd: int, t_acc: int, stamp: float,
) -> None:  # fmt: skip
    """OPEN_DRONE_ID_LOCATION with hostile fields: never a crash or a bad setpoint; a report
    without an identity, a position or a finite altitude is refused and counted."""
    h = Harness(CFG, 5)
    h.core.set_utc_offset(1_800_000_000.0)
    msg = h.other.open_drone_id_location_encode(
        0, 0, list(ident.ljust(20, b"\0")), status, direction, speed, climb, lat, lon, baro,
        geo, 0, -1000.0, hor, ver, 0, spd, stamp, t_acc,
    )  # fmt: skip
    before = sum(h.core.decoder.rejected.values()) + sum(h.core.bank.rejected.values())
    used = h.core.reports_used
    _clean(h, [bytes(msg.pack(h.other))])
    after = sum(h.core.decoder.rejected.values()) + sum(h.core.bank.rejected.values())
    no_alt = not any(math.isfinite(a) and a > -1000.0 for a in (baro, geo))
    if not ident.strip(b"\0") or (lat == 0 and lon == 0) or no_alt:
        assert h.core.reports_used == used and after > before  # refused, and counted


@FUZZ
@given(
    st.integers(0, 2**64 - 1),
    st.binary(max_size=18),
    int32,
    int32,
    int32,
    int16,
    int16,
    int16,
    uint16,
    uint16,
    uint16,
    uint8,
)
@pytest.mark.slow
def test_utm_field_values(
    time_us: int, uas: bytes, lat: int, lon: int, alt: int, vx: int, vy: int, vz: int,
    h_acc: int, v_acc: int, vel_acc: int, flags: int,
) -> None:  # fmt: skip
    """UTM_GLOBAL_POSITION with hostile fields: never a crash or a bad setpoint; a report
    without a UAS ID, a position or an altitude is refused and counted."""
    h = Harness(CFG, 6)
    h.core.set_utc_offset(1_800_000_000.0)
    msg = h.other.utm_global_position_encode(
        time_us, list(uas.ljust(18, b"\0")), lat, lon, alt, 0, vx, vy, vz, h_acc, v_acc,
        vel_acc, 0, 0, 0, 0, 3, flags,
    )  # fmt: skip
    before = sum(h.core.decoder.rejected.values()) + sum(h.core.bank.rejected.values())
    used = h.core.reports_used
    _clean(h, [bytes(msg.pack(h.other))])
    after = sum(h.core.decoder.rejected.values()) + sum(h.core.bank.rejected.values())
    need = 0b1110  # UAS ID, position, altitude available
    if not uas.strip(b"\0") or flags & need != need:
        assert h.core.reports_used == used and after > before  # refused, and counted


@pytest.mark.slow
@FUZZ
@given(st.lists(floats, min_size=6, max_size=6), uint32)
def test_own_state_field_values(vals: list[float], t_ms: int) -> None:
    h = Harness(CFG, 3)
    msg = h.vehicle.local_position_ned_encode(t_ms, *vals)
    h.core.handle_vehicle(bytes(msg.pack(h.vehicle)), h.t)
    if not all(math.isfinite(v) for v in vals):
        assert h.core.decoder.rejected["non-finite own state"] >= 1
    assert h.feed([], 0.02) == 0


@pytest.mark.slow
@FUZZ
@given(st.lists(st.floats(-200.0, 5.0), min_size=1, max_size=30))
def test_receive_time_going_backwards(steps: list[float]) -> None:
    h = Harness(CFG, 4)
    for dt in steps:
        assert h.feed([h._adsb()], dt) == 0


def test_flood_of_ten_thousand_messages_in_a_second() -> None:
    h = Harness(CFG, 5)
    flood = []
    for k in range(10_000):
        msg = h.other.adsb_vehicle_encode(
            0x100000 + k, 473977420 + k, 85455940, 0, 538000, 0, 500, 0, b"F", 14, 0, 0x1FF, 0
        )
        flood.append(bytes(msg.pack(h.other)))
    assert h.feed(flood, 1e-4) == 0
    c = h.core.counters()
    assert c["received"]["ADSB_VEHICLE"] >= 10_000
    assert c["rejected_reports"].get("too many tracks", 0) > 0  # max_tracks holds
    assert h.core.bank.n_tracks() <= CFG.estimator.max_tracks


@pytest.mark.slow
def test_bounded_campaign_of_mixed_cases() -> None:
    res = run_fuzz(CFG, 400, seed=11)
    assert res.cases == 400 and res.crashes == 0 and res.bad_setpoints == 0
    assert res.setpoints > 400  # it kept commanding throughout
    mav = res.rejected["rejected_mavlink"]
    for reason in ("invalid ICAO address", "lat/lon out of range", "non-finite own state"):
        assert mav.get(reason, 0) > 0, (reason, mav)
