"""MQTT against a real mosquitto: status, events, fleet feed, broker loss, security."""

from __future__ import annotations

import asyncio
import dataclasses
import datetime
import json
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import aiomqtt
import jsonschema  # type: ignore[import-untyped]
import numpy as np
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import CompanionConfig, MqttConfig, load_config, load_section
from companion.errors import ConfigError
from companion.fleet import geohash
from companion.fleet.feed import FleetReport, decode_report, encode_report
from companion.fleet.mqtt import MqttLink
from companion.logs.flightlog import iter_log
from sim_bridge.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS
from tools.broker import COMPANION_ACL, Mosquitto, TlsFiles
from tools.sitl import run_realtime

SCHEMAS = {
    name: json.loads((ROOT / "docs" / "schemas" / f"{name}.schema.json").read_text())
    for name in ("status", "event", "availability", "fleet_report")
}
CFG = load_config(ROOT / "configs" / "companion.toml")
USERS = {"companion-1": "pw-one", "companion-2": "pw-two", "ground": "pw-ground"}
ACL = COMPANION_ACL + "user ground\ntopic read #\n"


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Mosquitto]:
    with Mosquitto(tmp_path / "broker", users=USERS, acl=ACL) as b:
        yield b


# -- pure parts ------------------------------------------------------------------------------
def test_geohash_reference_values() -> None:
    assert geohash.encode(57.64911, 10.40744, 11) == "u4pruydqqvj"  # the Wikipedia example
    assert geohash.encode(-25.382708, -49.265506, 8) == "6gkzwgjz"
    assert len(geohash.block(47.0, 8.0, 6)) == 9
    assert len(geohash.block(89.99, 179.99, 3)) == 6  # pole: no row above; lon wraps
    with pytest.raises(ValueError, match="cannot geohash"):
        geohash.encode(math.nan, 0.0, 6)


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-80.0, 80.0),
    st.floats(-180.0, 180.0),
    st.floats(0.0, 2 * math.pi),
    st.floats(0.0, 0.999),
    st.integers(4, 7),
)
def test_geohash_block_hears_everyone_within_a_cell(
    lat: float, lon: float, bearing: float, frac: float, precision: int
) -> None:
    """A sender closer than the smaller cell side is always in the receiver's 3x3 block."""
    ns_m, ew_m = geohash.cell_size_m(precision, lat)
    d = frac * min(ns_m, ew_m * math.cos(math.radians(1.0)))
    lat2 = lat + d * math.cos(bearing) / 111_320.0
    lon2 = lon + d * math.sin(bearing) / (111_320.0 * math.cos(math.radians(lat2)))
    lon2 = (lon2 + 180.0) % 360.0 - 180.0
    assert geohash.encode(lat2, lon2, precision) in geohash.block(lat, lon, precision)


def _report(**kw: Any) -> dict[str, Any]:
    rep = FleetReport("companion-2", 1000.0, 47.0, 8.0, 500.0, (1.0, 0.0, 0.0), 5.0)
    doc: dict[str, Any] = json.loads(encode_report(rep))
    doc.update(kw)
    return doc


@pytest.mark.parametrize(
    ("topic", "doc", "reason"),
    [
        ("fleet/u0/companion-1", _report(sender="companion-1"), "own report"),
        ("fleet/u0/companion-3", _report(), "sender differs from topic"),
        ("fleet/u0/companion-2", _report(t_unix_s=990.0), "stale"),
        ("fleet/u0/companion-2", _report(t_unix_s=1002.0), "future-dated"),
        ("fleet/u0/companion-2", _report(lat_deg=91.0), "lat/lon out of range"),
        ("fleet/u0/companion-2", _report(accuracy_m=0.0), "invalid accuracy"),
        ("fleet/u0/companion-2", _report(alt_m="high"), "invalid field: alt_m is not a number"),
        ("fleet/u0/companion-2", _report(v_ned_mps=[1, 2]), "invalid field: v_ned_mps is not"),
        ("fleet/u0/companion-2", _report(schema="x/2"), "unknown schema"),
        ("fleet/u0/x/companion-2", _report(), "unexpected topic"),
    ],
)
def test_fleet_report_refusals_name_the_problem(topic: str, doc: Any, reason: str) -> None:
    got = decode_report(topic, json.dumps(doc).encode(), "fleet", "companion-1", 1000.0, 3.0, 0.5)
    assert isinstance(got, str) and got.startswith(reason)


def test_fleet_report_refuses_nan_and_garbage() -> None:
    nan = encode_report(FleetReport("companion-2", 1000.0, math.nan, 8.0, 1.0, None, None))
    assert decode_report("fleet/u0/companion-2", nan, "fleet", "me", 1000.0, 3.0, 0.5) == (
        "invalid field: lat_deg is not finite"
    )
    assert decode_report("fleet/u0/c", b"\xff\x00", "fleet", "me", 0.0, 3.0, 0.5) == "not JSON"
    good = encode_report(FleetReport("companion-2", 999.0, 47.0, 8.0, 1.0, None, None))
    rep = decode_report("fleet/u0/companion-2", good, "fleet", "me", 1000.0, 3.0, 0.5)
    assert isinstance(rep, FleetReport) and rep.lat_deg == 47.0
    jsonschema.validate(json.loads(good), SCHEMAS["fleet_report"])


def test_mqtt_config_errors_name_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown key 'mqtt\.hots'"):
        load_section(CompanionConfig, {"mqtt": {"hots": "x"}})
    with pytest.raises(ConfigError, match=r"mqtt\.client_id"):
        load_section(CompanionConfig, {"mqtt": {"client_id": "a/b"}})
    # Configuration does no I/O: a missing TLS file is refused when the link is made.
    tls = load_section(CompanionConfig, {"mqtt": {"tls": True, "ca_file": str(tmp_path / "x")}})
    with pytest.raises(ConfigError, match=r"mqtt\.ca_file = .*x': No such file"):
        MqttLink(tls.mqtt, "me", lambda: None)
    with pytest.raises(ConfigError, match=r"mqtt\.port = 0"):
        load_section(CompanionConfig, {"mqtt": {"port": 0}})


# -- helpers for the real-broker tests ----------------------------------------------------------
class Observer:
    """A ground station on its own thread: subscribes to `companion/#` as user 'ground' and
    keeps every message with its arrival time; reconnects when the broker goes away."""

    def __init__(self, port: int, topics: tuple[str, ...] = ("companion/#",)) -> None:
        self.port = port
        self.topics = topics
        self.messages: list[tuple[float, str, dict[str, Any]]] = []
        self.connects = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)

    async def _run(self) -> None:
        while not self._stop.is_set():
            try:
                async with aiomqtt.Client(
                    "127.0.0.1", self.port, username="ground", password=USERS["ground"]
                ) as c:
                    self.connects += 1
                    for t in self.topics:
                        await c.subscribe(t, qos=1)
                    async for m in c.messages:
                        assert isinstance(m.payload, bytes)
                        self.messages.append((time.time(), str(m.topic), json.loads(m.payload)))
                        if self._stop.is_set():
                            return
            except aiomqtt.MqttError:
                await asyncio.sleep(0.2)

    def __enter__(self) -> Observer:
        self._thread.start()
        time.sleep(0.5)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def of(self, suffix: str) -> list[tuple[float, dict[str, Any]]]:
        return [(t, d) for t, topic, d in self.messages if topic.endswith(suffix)]


def _short(name: str, tmp: Path, duration_s: float) -> Path:
    text = (SCENARIOS / f"{name}.toml").read_text()
    lines = [
        f"duration_s = {duration_s}" if ln.startswith("duration_s") else ln
        for ln in text.splitlines()
    ]
    path = tmp / f"{name}-short.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _mqtt_cfg(port: int, user: str, **kw: Any) -> CompanionConfig:
    mq = MqttConfig(
        enabled=True,
        port=port,
        client_id=kw.pop("client_id", user),
        username=user,
        password=kw.pop("password", USERS.get(user, "")),
        **kw,
    )
    return dataclasses.replace(CFG, mqtt=mq)


def _sitl(scenario_path: Path, cfg: CompanionConfig, out: Path) -> dict[str, Any]:
    return run_realtime(load_scenario(scenario_path), scenario_path, cfg, out)


def _log_events(summary: dict[str, Any]) -> list[dict[str, str]]:
    events: list[dict[str, str]] = []
    for topic, rec in iter_log(Path(summary["logs"]["flight_log"])):
        if topic == "/companion/tick":
            events += rec.get("events", [])
    return events


# -- real broker, real SITL ----------------------------------------------------------------------
@pytest.mark.slow
def test_status_and_events_during_sitl(broker: Mosquitto, tmp_path: Path) -> None:
    cfg = _mqtt_cfg(broker.port, "companion-1")
    with Observer(broker.port) as obs:
        s = _sitl(_short("head_on", tmp_path, 32.0), cfg, tmp_path / "run")
        time.sleep(1.0)
    assert s["violations"] == 0 and s["exit_codes"]["companion"] == 0, s
    status = obs.of("/companion-1/status")
    for _, doc in status:
        jsonschema.validate(doc, SCHEMAS["status"])
    commanding = [(t, d) for t, d in status if d["commanding"]]
    assert commanding, "no status while commanding"
    span = status[-1][0] - status[0][0]
    rate = (len(status) - 1) / span
    assert 0.6 * cfg.mqtt.status_hz <= rate <= 1.1 * cfg.mqtt.status_hz, (rate, len(status))
    seqs = [d["seq"] for _, d in status]
    assert seqs == sorted(set(seqs))
    assert any(d["neighbors"] and d["neighbors"][0]["source"] == "adsb" for _, d in status)
    # Events: each once, in order, exactly the transitions the flight log recorded.
    events = [d for _, d in obs.of("/companion-1/events")]
    for doc in events:
        jsonschema.validate(doc, SCHEMAS["event"])
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    logged = _log_events(s)
    kinds = [e["kind"] for e in events]
    assert kinds[: len(logged)] == [e["kind"] for e in logged]
    tail = kinds[len(logged) :]  # the shutdown, after the last tick, closes open episodes
    assert tail[0] == "commanding_stop" and set(tail[1:]) <= {"intervention_end", "fallback_end"}
    assert "intervention_start" in kinds and kinds[0] == "commanding_start"
    # Availability: online on connect, offline (retained) on exit.
    avail = [d for _, d in obs.of("/companion-1/availability")]
    for doc in avail:
        jsonschema.validate(doc, SCHEMAS["availability"])
    assert avail[0]["online"] and not avail[-1]["online"]
    with Observer(broker.port, ("companion/companion-1/availability",)) as late:
        time.sleep(0.5)
    assert [d["online"] for _, d in late.of("/availability")] == [False]  # retained


def _two_sky_scenarios(tmp: Path) -> tuple[Path, Path]:
    """Two drones flying at each other along the same line, each in its own simulator, with
    the same EKF origin; no ADS-B, no intruders: they know of each other only via MQTT."""
    paths = []
    for name, start, goal in (("a", "0.0, 0.0", "300.0, 0.0"), ("b", "300.0, 2.0", "0.0, 2.0")):
        path = tmp / f"{name}.toml"
        path.write_text(
            f'name = "fleet-{name}"\nduration_s = 45.0\ndt_s = 0.02\n'
            "[sim]\nhome_lat_deg = 47.397742\nhome_lon_deg = 8.545594\n"
            f"[own]\nstart_ned_m = [{start}, -50.0]\ngoal_ned_m = [{goal}, -50.0]\n"
        )
        paths.append(path)
    return paths[0], paths[1]


def _truth_by_wall_clock(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import csv

    t, p = [], []
    with path.open() as fh:
        for r in csv.DictReader(fh):
            if r["id"] == "own":
                t.append(float(r["t_unix_s"]))
                p.append([float(r["north_m"]), float(r["east_m"]), float(r["down_m"])])
    return np.asarray(t), np.asarray(p)


@pytest.mark.slow
def test_two_companions_share_positions_only_through_the_broker(
    broker: Mosquitto, tmp_path: Path
) -> None:
    a_path, b_path = _two_sky_scenarios(tmp_path)
    traffic = dataclasses.replace(CFG.traffic, adsb=False, cooperative=False)
    cfgs = [
        dataclasses.replace(_mqtt_cfg(broker.port, name, fleet=True), traffic=traffic)
        for name in ("companion-1", "companion-2")
    ]
    results: dict[str, dict[str, Any]] = {}

    def fly(key: str, path: Path, cfg: CompanionConfig) -> None:
        results[key] = _sitl(path, cfg, tmp_path / key)

    threads = [
        threading.Thread(target=fly, args=("a", a_path, cfgs[0])),
        threading.Thread(target=fly, args=("b", b_path, cfgs[1])),
    ]
    for th in threads:
        th.start()
    for th in threads:
        th.join(120)
    ta, pa = _truth_by_wall_clock(tmp_path / "a" / "truth.csv")
    tb, pb = _truth_by_wall_clock(tmp_path / "b" / "truth.csv")
    t0, t1 = max(ta[0], tb[0]), min(ta[-1], tb[-1])
    grid = np.arange(t0, t1, 0.01)
    pa_g = np.stack([np.interp(grid, ta, pa[:, k]) for k in range(3)], axis=1)
    pb_g = np.stack([np.interp(grid, tb, pb[:, k]) for k in range(3)], axis=1)
    sep = np.hypot(pa_g[:, 0] - pb_g[:, 0], pa_g[:, 1] - pb_g[:, 1])
    r_min = CFG.barrier.r_h_m
    assert sep.min() >= r_min, sep.min()
    assert float(np.min(np.abs(pa_g[:, 0] - pb_g[:, 0]))) < 5.0  # they did pass each other
    for key, other in (("a", "companion-2"), ("b", "companion-1")):
        s = results[key]
        assert s["exit_codes"] == {"sim_bridge": 0, "companion": 0}
        assert s["ticks_commanding"] > 0.9 * s["ticks"]
        sources = set()
        for topic, rec in iter_log(Path(s["logs"]["flight_log"])):
            if topic == "/companion/tick":
                sources |= {(nb["id"], nb["source"]) for nb in rec["neighbors"]}
        assert sources == {(f"fleet:{other}", "mqtt")}, sources
        assert s["interventions_ticks"] > 0
        assert s["counters"]["mqtt"]["fleet_published"] > 0


@pytest.mark.slow
def test_broker_killed_and_restarted_mid_flight(broker: Mosquitto, tmp_path: Path) -> None:
    cfg = _mqtt_cfg(broker.port, "companion-1", reconnect_max_s=1.0)
    path = _short("head_on", tmp_path, 30.0)
    result: dict[str, Any] = {}
    flight = threading.Thread(target=lambda: result.update(_sitl(path, cfg, tmp_path / "run")))
    with Observer(broker.port) as obs:
        flight.start()
        time.sleep(8.0)
        broker.kill()
        t_kill = time.time()
        time.sleep(4.0)
        broker.start()
        t_back = time.time()
        flight.join(120)
        time.sleep(0.5)
    s = result
    assert s["exit_codes"] == {"sim_bridge": 0, "companion": 0}
    assert s["violations"] == 0
    assert s["ticks_commanding"] > 0.9 * s["ticks"]  # the control loop did not wait on MQTT
    assert s["counters"]["mqtt"]["connects"] >= 2
    status = obs.of("/companion-1/status")
    assert any(t < t_kill for t, _ in status)
    after = [d for t, d in status if t > t_back]
    assert len(after) > 5 * cfg.mqtt.status_hz  # status resumed
    log = (tmp_path / "run" / "companion.log").read_text()
    assert "connection lost" in log and "Traceback" not in log


@pytest.mark.slow
def test_wrong_password_and_acl_violation_refused_flight_unaffected(
    broker: Mosquitto, tmp_path: Path
) -> None:
    path = _short("head_on", tmp_path, 30.0)
    wrong_pw = _mqtt_cfg(broker.port, "companion-1", password="guess")
    # Authenticates as companion-2 but names itself companion-1: the ACL (%u) refuses it.
    impostor = _mqtt_cfg(broker.port, "companion-2", client_id="companion-1", fleet=True)
    results: dict[str, dict[str, Any]] = {}
    runs = {"pw": wrong_pw, "acl": impostor}
    with Observer(broker.port, ("companion/#", "fleet/#")) as obs:
        threads = [
            threading.Thread(
                target=lambda k=k, c=c: results.__setitem__(k, _sitl(path, c, tmp_path / k))
            )
            for k, c in runs.items()
        ]
        for th in threads:
            th.start()
        for th in threads:
            th.join(120)
    for k, s in results.items():
        assert s["exit_codes"] == {"sim_bridge": 0, "companion": 0}, k
        assert s["violations"] == 0, k
        assert s["ticks_commanding"] > 0.9 * s["ticks"], k
    pw_log = (tmp_path / "pw" / "companion.log").read_text()
    assert "connect refused" in pw_log and "not authori" in pw_log.lower()
    assert results["pw"]["counters"]["mqtt"].get("connects", 0) == 0
    acl_log = (tmp_path / "acl" / "companion.log").read_text()
    assert "probably refusing our publications" in acl_log
    assert results["acl"]["counters"]["mqtt"]["publish_not_confirmed"] >= 1
    assert obs.messages == []  # nothing under anyone's name got through
    assert "Traceback" not in pw_log + acl_log


# -- TLS ------------------------------------------------------------------------------------------
def _pki(tmp: Path) -> tuple[TlsFiles, Path, Path]:
    """A CA, a server certificate for 127.0.0.1/localhost and a client certificate."""
    import ipaddress

    now = datetime.datetime.now(datetime.UTC)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> Path:
        path.write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            )
        )
        return path

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(name("test CA"))
        .issuer_name(name("test CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )

    def leaf(cn: str, san: list[x509.GeneralName]) -> tuple[x509.Certificate, Any]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(name(cn))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        return cert, key

    tmp.mkdir(parents=True, exist_ok=True)
    ca_path = tmp / "ca.pem"
    ca_path.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    srv, srv_key = leaf(
        "localhost",
        [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))],
    )
    (tmp / "server.pem").write_bytes(srv.public_bytes(serialization.Encoding.PEM))
    cli, cli_key = leaf("companion-1", [x509.DNSName("companion-1")])
    (tmp / "client.pem").write_bytes(cli.public_bytes(serialization.Encoding.PEM))
    files = TlsFiles(ca_path, tmp / "server.pem", write_key(srv_key, tmp / "server.key"), True)
    return files, tmp / "client.pem", write_key(cli_key, tmp / "client.key")


def _collect(seconds: float, make: Callable[[], MqttLink]) -> Counter[str]:
    """Run a link for `seconds`, stop it, return its counters."""

    async def main() -> Counter[str]:
        link = make()
        stop = asyncio.Event()
        task = asyncio.create_task(link.run(stop))
        await asyncio.sleep(seconds)
        stop.set()
        await task
        return link.counters

    return asyncio.run(main())


@pytest.mark.slow
def test_tls_with_client_certificate(tmp_path: Path) -> None:
    files, cert, key = _pki(tmp_path / "pki")
    with Mosquitto(tmp_path / "broker", users=USERS, acl=ACL, tls=files) as b:
        cfg = _mqtt_cfg(
            b.port,
            "companion-1",
            tls=True,
            ca_file=str(files.ca_file),
            cert_file=str(cert),
            key_file=str(key),
            host="localhost",
        ).mqtt
        record = {"n": 0}

        def status() -> dict[str, Any]:
            record["n"] += 1
            return {"n": record["n"]}

        counters = _collect(2.0, lambda: MqttLink(cfg, "companion-1", status))
        assert counters["connects"] == 1 and counters["status_published"] >= 5, counters
        assert "publish_not_confirmed" not in counters
        # Without the client certificate the broker refuses the handshake.
        bare = dataclasses.replace(cfg, cert_file="", key_file="")
        counters = _collect(1.5, lambda: MqttLink(bare, "companion-1", status))
        assert counters.get("connects", 0) == 0 and counters["connection lost"] >= 1, counters


def test_unreachable_broker_is_retried_with_backoff_never_raised() -> None:
    cfg = MqttConfig(enabled=True, port=1, reconnect_min_s=0.05, reconnect_max_s=0.2)
    counters = _collect(1.0, lambda: MqttLink(cfg, "companion-1", lambda: None))
    assert counters["connection lost"] >= 3 and counters.get("connects", 0) == 0


def test_collision_message_names_fleet_tracks_by_crc32() -> None:
    import zlib

    from pymavlink.dialects.v20 import common as M

    from companion.link.codec import THREAT_HIGH, Encoder

    pkt = Encoder(CFG.link).collision(["fleet:companion-2"], THREAT_HIGH, 3.0, 12.0, 1.0)
    msg = M.MAVLink(None).parse_char(pkt)
    assert msg.get_type() == "COLLISION"
    assert msg.src == M.MAV_COLLISION_SRC_MAVLINK_GPS_GLOBAL_INT
    assert msg.id == zlib.crc32(b"companion-2")
    # One aircraft on several sources: named by its ICAO address, as ArduPilot's GCSes match.
    both = Encoder(CFG.link).collision(
        ["fleet:companion-2", "rid:X", "icao:ABCDEF"], THREAT_HIGH, 3.0, 12.0, 1.0
    )
    msg = M.MAVLink(None).parse_char(both)
    assert (msg.src, msg.id) == (M.MAV_COLLISION_SRC_ADSB, 0xABCDEF)
