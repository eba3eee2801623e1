"""MAVLink decoding: ADS-B filtering, time stamps, cooperative neighbors, Remote ID, bad
frames."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from companion.config import LinkConfig, TrafficConfig
from companion.core.report import SIGMAS_PER_ACCURACY, NeighborReport
from companion.link.codec import Decoder, Identity, OwnState
from companion.placement import Origin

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
    callsign: bytes = b"TEST\0\0\0\0\0",
    emitter: int = M.ADSB_EMITTER_TYPE_UAV,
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
        callsign,
        emitter,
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
    # pressure altitude: its offset is vertical only, the horizontal accuracy unchanged
    assert rep_p.accuracy_m == pytest.approx(15.0) and rep.altitude_error_m == 0.0
    assert rep_p.altitude_error_m == pytest.approx(30.0)


def test_each_source_states_its_configured_speed_bound() -> None:
    """ADS-B by emitter category (UAV or not), the others by source; 0 configures none."""
    dec, ap = _decoder(adsb_uav_speed_max_mps=13.0, adsb_speed_max_mps=130.0)
    [uav] = dec.decode(_adsb(ap), 10.0)
    [light] = dec.decode(_adsb(ap, icao=0x123456, emitter=M.ADSB_EMITTER_TYPE_LIGHT), 10.0)
    assert isinstance(uav, NeighborReport) and isinstance(light, NeighborReport)
    assert uav.speed_max_mps == 13.0 and light.speed_max_mps == 130.0
    dec, ap = _decoder()
    [rep] = dec.decode(_adsb(ap), 10.0)
    assert isinstance(rep, NeighborReport) and rep.speed_max_mps is None
    traffic = TrafficConfig(cooperative_speed_max_mps=15.0, utm_speed_max_mps=40.0)
    assert traffic.speed_max("mavlink") == traffic.speed_max("mqtt") == 15.0
    assert traffic.speed_max("utm") == 40.0 and traffic.speed_max("remote_id") is None


def test_an_adsb_callsign_names_the_track_in_printable_ascii_only() -> None:
    """The operator reads the callsign (STATUSTEXT): kept only when flagged valid, control
    and non-ASCII bytes dropped, the newest 1024 tracks' only."""
    dec, ap = _decoder()
    dec.decode(_adsb(ap), 1.0)
    assert dec.callsigns == {}  # VALID_CALLSIGN not set
    named = VALID | M.ADSB_FLAGS_VALID_CALLSIGN
    dec.decode(_adsb(ap, flags=named, callsign=b"X\x07\xffING\n"), 1.0)
    assert dec.callsigns == {"icao:ABCDEF": "XING"}
    for icao in range(1, 1100):
        dec.decode(_adsb(ap, icao=icao, flags=named, callsign=b"C"), 1.0)
    assert len(dec.callsigns) == 1024 and "icao:ABCDEF" not in dec.callsigns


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


# -- Remote ID ----------------------------------------------------------------------------------
UTC0 = 1_800_000_000.0  # UTC at companion time 0 in these tests: 08:00:00 on the hour


def _rid(ap: M.MAVLink, **kw: Any) -> bytes:
    f: dict[str, Any] = {
        "id_or_mac": list(b"RID-TEST".ljust(20, b"\0")),
        "status": M.MAV_ODID_STATUS_AIRBORNE,
        "direction": 9000,  # east
        "speed_horizontal": 1200,
        "speed_vertical": -150,  # descending 1.5 m/s
        "latitude": round((HOME[0] + 0.001) * 1e7),
        "longitude": round(HOME[1] * 1e7),
        "altitude_barometric": -1000.0,
        "altitude_geodetic": 538.0 + 47.0,  # ellipsoidal; the geoid is 47 m up here
        "height_reference": 0,
        "height": -1000.0,
        "horizontal_accuracy": M.MAV_ODID_HOR_ACC_10_METER,
        "vertical_accuracy": M.MAV_ODID_VER_ACC_3_METER,
        "barometer_accuracy": 0,
        "speed_accuracy": M.MAV_ODID_SPEED_ACC_1_METERS_PER_SECOND,
        "timestamp": 118.5,  # 08:01:58.5
        "timestamp_accuracy": 1,
    } | kw
    return bytes(ap.open_drone_id_location_encode(0, 0, *f.values()).pack(ap))


def test_remote_id_location_becomes_a_report_with_its_stated_accuracy_and_age() -> None:
    dec, ap = _decoder(geoid_height_m=47.0)
    dec.placement.utc_offset_s = UTC0
    [rep] = dec.decode(_rid(ap), 120.0)  # received 08:02:00.0: 1.5 s after the stamp
    assert isinstance(rep, NeighborReport)
    assert rep.id == "rid:RID-TEST" and rep.source == "remote_id"
    # the stamp is cut to tenths: measured in [118.5, 118.6), dated at its middle, ± 0.05 s
    # and ± the stated time accuracy (MAV_ODID_TIME_ACC 1: 0.1 s)
    assert rep.t_s == pytest.approx(120.0 - 1.5 + 0.05)
    assert rep.time_uncertainty_s == pytest.approx(0.15)
    assert rep.p_ned_m[0] == pytest.approx(111.2, abs=0.5)
    assert rep.p_ned_m[2] == pytest.approx(-50.0, abs=0.1)  # AMSL = HAE − geoid height
    assert rep.v_ned_mps is not None
    assert rep.v_ned_mps == pytest.approx([0.0, 12.0, 1.5], abs=1e-9)
    assert rep.accuracy_m == pytest.approx(10.0)  # max(horizontal 10 m, vertical 3 m)
    assert rep.velocity_accuracy_mps == pytest.approx(1.0)
    # Across the hour: stamped 59:59.5, received 00:00.5 → 1 s old, not 59 minutes.
    [late] = dec.decode(_rid(ap, timestamp=3599.5), 3600.0 * 2 + 0.5)
    assert isinstance(late, NeighborReport)
    assert late.t_s == pytest.approx(7200.5 - 1.0 + 0.05)


def test_remote_id_unknowns_widen_or_refuse_with_named_reasons() -> None:
    dec, ap = _decoder()
    [rep] = dec.decode(_rid(ap, timestamp=float(0xFFFF)), 50.0)  # no UTC, unknown stamp
    assert isinstance(rep, NeighborReport)
    assert rep.t_s == pytest.approx(49.5) and rep.time_uncertainty_s == pytest.approx(0.5)
    [baro] = dec.decode(
        _rid(ap, altitude_geodetic=-1000.0, altitude_barometric=538.0, horizontal_accuracy=0),
        50.0,
    )
    assert isinstance(baro, NeighborReport)
    assert baro.accuracy_m == pytest.approx(30.0)  # default horizontal accuracy
    assert baro.altitude_error_m == pytest.approx(150.0)  # standard pressure: vertical only
    [still] = dec.decode(_rid(ap, speed_horizontal=25500), 50.0)
    assert isinstance(still, NeighborReport) and still.v_ned_mps is None
    dec.placement.utc_offset_s = UTC0
    refused = {
        "remote ID: no id_or_mac (own or unidentified)": _rid(ap, id_or_mac=[0] * 20),
        "remote ID: position unknown": _rid(ap, latitude=0, longitude=0),
        "remote ID: altitude unknown": _rid(ap, altitude_geodetic=float("nan")),
        "remote ID: timestamp in the future": _rid(ap, timestamp=130.0),
        "lat/lon out of range": _rid(ap, latitude=95 * 10**7),
    }
    own, _ = _decoder(own_remote_id="RID-TEST")
    assert own.decode(_rid(ap), 1.0) == [] and own.rejected["remote ID: own transmitter"] == 1
    for reason, frame in refused.items():
        assert dec.decode(frame, 120.0) == [], reason
        assert dec.rejected[reason] == 1, (reason, dec.rejected)


def test_remote_id_can_be_switched_off() -> None:
    dec, ap = _decoder(remote_id=False)
    assert dec.decode(_rid(ap), 1.0) == []
    assert dec.received["OPEN_DRONE_ID_LOCATION"] == 1


def test_the_autopilots_system_time_is_the_remote_id_clock() -> None:
    """SYSTEM_TIME from the vehicle (its GNSS time) sets the UTC that Remote ID stamps are
    read against, over the host's; from another system it is ignored; nonsense is refused."""
    dec, ap = _decoder()
    dec.placement.utc_offset_s = UTC0 + 30.0  # a host clock 30 s off
    t_rx = 100.0
    st = ap.system_time_encode(round((UTC0 + 120.0) * 1e6), 0)  # the vehicle: 08:02:00 UTC
    assert dec.decode(bytes(st.pack(ap)), t_rx) == []
    assert dec.placement.utc_offset_s == pytest.approx(UTC0 + 20.0)
    [rep] = dec.decode(_rid(ap, timestamp=119.0), t_rx)  # stamped 1 s before
    assert isinstance(rep, NeighborReport) and rep.t_s == pytest.approx(t_rx - 1.0 + 0.05)
    other = M.MAVLink(None, srcSystem=42, srcComponent=1)
    dec.decode(bytes(other.system_time_encode(round(UTC0 * 1e6), 0).pack(other)), t_rx)
    assert dec.placement.utc_offset_s == pytest.approx(UTC0 + 20.0)
    dec.decode(bytes(ap.system_time_encode(10**9, 0).pack(ap)), t_rx)  # 1970: refused
    assert dec.rejected["SYSTEM_TIME out of range"] == 1
    assert dec.placement.utc_offset_s == pytest.approx(UTC0 + 20.0)


RELAY = M.MAVLink(None, srcSystem=251, srcComponent=1)  # a UTM client beside the vehicle


def _utm(ap: M.MAVLink = RELAY, **kw: Any) -> bytes:
    flags = (
        M.UTM_DATA_AVAIL_FLAGS_TIME_VALID
        | M.UTM_DATA_AVAIL_FLAGS_UAS_ID_AVAILABLE
        | M.UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE
        | M.UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE
        | M.UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE
        | M.UTM_DATA_AVAIL_FLAGS_VERTICAL_VELO_AVAILABLE
    )
    f: dict[str, Any] = {
        "time": round((UTC0 + 118.5) * 1e6),
        "uas_id": list(b"UTM-TEST".ljust(18, b"\0")),
        "lat": round((HOME[0] + 0.001) * 1e7),
        "lon": round(HOME[1] * 1e7),
        "alt": round((538.0 + 47.0) * 1000),  # WGS-84 ellipsoid height
        "relative_alt": 50_000,
        "vx": 0,
        "vy": 1200,
        "vz": 150,  # down, cm/s
        "h_acc": 4000,  # 1 σ, mm
        "v_acc": 2000,
        "vel_acc": 50,  # 1 σ, cm/s
        "next_lat": 0,
        "next_lon": 0,
        "next_alt": 0,
        "update_rate": 100,
        "flight_state": M.UTM_FLIGHT_STATE_AIRBORNE,
        "flags": flags,
    } | kw
    return bytes(ap.utm_global_position_encode(*f.values()).pack(ap))


def test_utm_global_position_becomes_a_report_with_its_accuracy_and_age() -> None:
    """UTM's 1-σ accuracies become 95 % radii, its UNIX time an age on the companion's UTC
    (SYSTEM_TIME), its ellipsoidal height AMSL with the site's geoid height."""
    dec, _ = _decoder(geoid_height_m=47.0)
    dec.placement.utc_offset_s = UTC0
    [rep] = dec.decode(_utm(), 120.0)
    assert isinstance(rep, NeighborReport)
    assert rep.id == "utm:UTM-TEST" and rep.source == "utm"
    assert rep.t_s == pytest.approx(118.5)
    assert rep.time_uncertainty_s == pytest.approx(0.05)
    assert rep.p_ned_m[0] == pytest.approx(111.2, abs=0.5)
    assert rep.p_ned_m[2] == pytest.approx(-50.0, abs=0.01)
    assert rep.v_ned_mps == pytest.approx([0.0, 12.0, 1.5], abs=1e-9)
    assert rep.accuracy_m == pytest.approx(SIGMAS_PER_ACCURACY * 4.0)
    assert rep.velocity_accuracy_mps == pytest.approx(SIGMAS_PER_ACCURACY * 0.5)
    [no_time] = dec.decode(_utm(flags=_utm_flags_without(M.UTM_DATA_AVAIL_FLAGS_TIME_VALID)), 50.0)
    assert isinstance(no_time, NeighborReport)
    assert no_time.t_s == pytest.approx(49.5) and no_time.time_uncertainty_s == pytest.approx(0.5)
    [defaults] = dec.decode(_utm(h_acc=0, vel_acc=0), 120.0)
    assert isinstance(defaults, NeighborReport)
    assert defaults.accuracy_m == 30.0 and defaults.velocity_accuracy_mps == 3.0
    [still] = dec.decode(
        _utm(flags=_utm_flags_without(M.UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE)), 120.0
    )
    assert isinstance(still, NeighborReport) and still.v_ned_mps is None


def _utm_flags_without(bit: int) -> int:
    return 0xFF & ~bit & ~int(M.UTM_DATA_AVAIL_FLAGS_NEXT_WAYPOINT_AVAILABLE)


def test_utm_refusals_are_named_and_counted() -> None:
    dec, ap = _decoder()
    dec.placement.utc_offset_s = UTC0
    refused = {
        "UTM: position, altitude or UAS ID not available": _utm(
            flags=_utm_flags_without(M.UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE)
        ),
        "UTM: empty UAS ID": _utm(uas_id=[0] * 18),
        "UTM: time in the future": _utm(time=round((UTC0 + 130.0) * 1e6)),
        "lat/lon out of range": _utm(lat=95 * 10**7),
    }
    for reason, frame in refused.items():
        assert dec.decode(frame, 120.0) == [], reason
        assert dec.rejected[reason] == 1, (reason, dec.rejected)
    # from the vehicle's system: its own (PX4 streams UTM_GLOBAL_POSITION of itself)
    assert dec.decode(_utm(ap), 120.0) == [] and dec.rejected["UTM: own vehicle"] == 1
    off, _ = _decoder(utm=False)
    assert off.decode(_utm(), 120.0) == [] and off.received["UTM_GLOBAL_POSITION"] == 1


def test_basic_id_names_the_remote_id_track() -> None:
    dec, ap = _decoder()
    rid = list(b"RID-TEST".ljust(20, b"\0"))
    serial = list(b"1581F5FJD2280".ljust(20, b"\0"))
    msg = ap.open_drone_id_basic_id_encode(
        0,
        0,
        rid,
        M.MAV_ODID_ID_TYPE_SERIAL_NUMBER,
        M.MAV_ODID_UA_TYPE_HELICOPTER_OR_MULTIROTOR,
        serial,
    )
    [ident] = dec.decode(bytes(msg.pack(ap)), 1.0)
    assert ident == Identity("rid:RID-TEST", "1581F5FJD2280", 1, 2)
    none = ap.open_drone_id_basic_id_encode(0, 0, rid, M.MAV_ODID_ID_TYPE_NONE, 0, serial)
    assert dec.decode(bytes(none.pack(ap)), 1.0) == []
    assert dec.rejected["remote ID: basic ID without id_or_mac or UAS ID"] == 1
