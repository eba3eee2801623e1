"""MAVLink decoding: ADS-B filtering, time stamps, cooperative neighbors, bad frames."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from companion.config import LinkConfig, TrafficConfig
from companion.core.observer import NeighborReport
from companion.link.codec import Decoder, Origin, OwnState

HOME = (47.397742, 8.545594, 488.0)
VALID = M.ADSB_FLAGS_VALID_COORDS | M.ADSB_FLAGS_VALID_ALTITUDE


def _decoder(**traffic: object) -> tuple[Decoder, Any]:
    dec = Decoder(LinkConfig(), TrafficConfig(**traffic))  # type: ignore[arg-type]
    ap = M.MAVLink(None, srcSystem=1, srcComponent=1)
    origin = ap.gps_global_origin_encode(
        round(HOME[0] * 1e7), round(HOME[1] * 1e7), round(HOME[2] * 1000), 0
    )
    evs = dec.decode(bytes(origin.pack(ap)), 0.0)
    assert isinstance(evs[0], Origin)
    return dec, ap


def _adsb(
    ap: M.MAVLink,
    icao: int = 0xABCDEF,
    flags: int = VALID,
    tslc: int = 2,
    lat: float = HOME[0] + 0.001,
    alt_type: int = 1,
) -> bytes:
    msg = ap.adsb_vehicle_encode(
        icao,
        round(lat * 1e7),
        round(HOME[1] * 1e7),
        alt_type,
        round(538.0 * 1000),
        9000,
        1000,
        0,
        b"TEST\0\0\0\0\0",
        14,
        tslc,
        flags,
        1200,
    )
    return bytes(msg.pack(ap))


def test_adsb_report_position_time_and_accuracy() -> None:
    dec, ap = _decoder(adsb_latency_s=0.4, own_icao=0x111111)
    [rep] = dec.decode(_adsb(ap), 10.0)
    assert isinstance(rep, NeighborReport)
    assert rep.id == "icao:ABCDEF" and rep.source == "adsb"
    # tslc 2 s, known latency 0.4 s, and the middle of the second tslc cannot show
    assert rep.t_s == pytest.approx(10.0 - 2 - 0.4 - 0.5)
    assert rep.time_uncertainty_s == pytest.approx(0.5)
    assert rep.velocity_accuracy_mps == pytest.approx(2.5)
    assert rep.p_ned_m[0] == pytest.approx(111.2, abs=0.5) and rep.p_ned_m[2] == pytest.approx(
        -50.0, abs=0.1
    )
    assert rep.v_ned_mps is None  # velocity not flagged valid
    [rep_p] = dec.decode(_adsb(ap, alt_type=0), 10.0)
    assert isinstance(rep_p, NeighborReport)
    assert rep_p.accuracy_m == pytest.approx(15.0 + 30.0)  # pressure altitude: wider


def test_adsb_filtering_reasons() -> None:
    dec, ap = _decoder(own_icao=0x111111, max_range_m=50.0)
    assert dec.decode(_adsb(ap, icao=0), 1.0) == []
    assert dec.decode(_adsb(ap, icao=0x111111), 1.0) == []
    assert dec.decode(_adsb(ap, flags=M.ADSB_FLAGS_VALID_COORDS), 1.0) == []
    own = ap.local_position_ned_encode(0, 0.0, 0.0, -50.0, 0.0, 0.0, 0.0)
    assert isinstance(dec.decode(bytes(own.pack(ap)), 1.0)[0], OwnState)
    assert dec.decode(_adsb(ap), 1.0) == []  # 111 m away, gate 50 m
    assert dec.rejected == {
        "invalid ICAO address": 1,
        "own ICAO address": 1,
        "coordinates or altitude not valid": 1,
        "out of range": 1,
    }


def test_no_origin_and_bad_frames_are_counted() -> None:
    dec = Decoder(LinkConfig(), TrafficConfig())
    ap = M.MAVLink(None, srcSystem=1, srcComponent=1)
    assert dec.decode(_adsb(ap), 1.0) == []
    assert dec.rejected["no NED origin yet"] == 1
    nan_pos = ap.local_position_ned_encode(0, float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0)
    assert dec.decode(bytes(nan_pos.pack(ap)), 1.0) == []
    assert dec.rejected["non-finite own state"] == 1
    good = bytes(ap.heartbeat_encode(2, 12, 0, 0, 0).pack(ap))
    assert dec.decode(good[:-3], 1.0) == [] and dec.rejected["truncated frame"] == 1
    assert len(dec.decode(good, 1.0)) == 1  # the next datagram is not corrupted


def test_cooperative_neighbor_from_other_system() -> None:
    dec, _ = _decoder()
    other = M.MAVLink(None, srcSystem=7, srcComponent=1)
    gpi = other.global_position_int_encode(
        0,
        round((HOME[0] + 0.0005) * 1e7),
        round(HOME[1] * 1e7),
        round((HOME[2] + 20) * 1000),
        20000,
        150,
        -50,
        0,
        0,
    )
    [rep] = dec.decode(bytes(gpi.pack(other)), 5.0)
    assert isinstance(rep, NeighborReport)
    assert rep.id == "sys:7" and rep.source == "mavlink" and rep.t_s == 5.0
    assert rep.v_ned_mps is not None and np.allclose(rep.v_ned_mps, [1.5, -0.5, 0.0])
