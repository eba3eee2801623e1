"""Locked links: peer pinning, MAVLink 2 signing, secrets that never reach a file or a stream.

The real-time cases fly `sim-bridge` + `companion run` as two processes over UDP; their
safety figures are the simulator's ground truth and its own counters (what the vehicle
received), never the companion's word.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as M

from companion.config import CompanionConfig, MqttConfig, load_config, load_section
from companion.errors import ConfigError
from companion.link.codec import Decoder, signing_state
from companion.link.signing import SigningClock, read_signing_key, wall_timestamp
from companion.link.transport import UdpTransport
from sim_bridge.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS
from tools.broker import COMPANION_ACL, Mosquitto
from tools.fuzz import run_udp_fuzz
from tools.sitl import Lockstep, free_udp_port, run_realtime, write_toml

CFG = load_config(ROOT / "configs" / "companion.toml")
CANARY_PASSWORD = "canary-pw-7f3a9c1e"


def _key_file(tmp: Path, name: str = "key.hex") -> tuple[Path, bytes]:
    key = os.urandom(32)
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / name
    path.write_text(key.hex() + "\n")
    return path, key


def _signed(cfg: CompanionConfig, key_file: Path) -> CompanionConfig:
    return dataclasses.replace(
        cfg, link=dataclasses.replace(cfg.link, signing_key_file=str(key_file))
    )


def _heartbeat(mav: M.MAVLink) -> bytes:
    return bytes(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))


def _secrets_absent(root: Path, secrets: list[bytes]) -> list[str]:
    """Files under `root` holding any of `secrets` (every byte of every file is read)."""
    return [
        str(p) for p in root.rglob("*") if p.is_file() and any(s in p.read_bytes() for s in secrets)
    ]


# -- signing and pinning, unit ------------------------------------------------------------------
def test_signature_checked_before_any_timestamp_is_believed() -> None:
    """Unsigned, wrongly signed and replayed frames are refused; a forged frame with a
    far-future timestamp does not lock the vehicle's stream out (pymavlink's own check
    would: it records the timestamp before it compares the signature)."""
    key = os.urandom(32)
    ts = wall_timestamp()
    vehicle = M.MAVLink(None, srcSystem=1, srcComponent=1)
    vehicle.signing = signing_state(key, 0, ts)
    forger = M.MAVLink(None, srcSystem=1, srcComponent=1)
    forger.signing = signing_state(os.urandom(32), 0, 2**47)
    plain = M.MAVLink(None, srcSystem=1, srcComponent=1)
    dec = Decoder(CFG.link, CFG.traffic, signing=signing_state(key, 1, ts))

    assert dec.decode(_heartbeat(vehicle), 0.0) and dec.from_peer
    assert dec.decode(_heartbeat(plain), 0.1) == [] and not dec.from_peer
    assert dec.decode(_heartbeat(forger), 0.2) == [] and not dec.from_peer
    good = _heartbeat(vehicle)
    assert dec.decode(good, 0.3) and dec.from_peer  # not locked out by the forged timestamp
    assert dec.decode(good, 0.4) == []  # a replay of it is refused
    assert dec.rejected["unsigned or badly signed frame"] == 3
    assert dec.frames == []  # nothing refused would reach the flight log


def test_pinned_peer_moves_only_after_it_went_silent() -> None:
    tr = UdpTransport("127.0.0.1", 0, listen=True, peer_timeout_s=2.0)
    vehicle, stranger = ("127.0.0.1", 14580), ("127.0.0.2", 40000)
    assert tr.admits(stranger, 0.0)  # nothing pinned yet: everything is parsed
    tr.pin(vehicle, 0.0)
    assert tr.peer == vehicle
    assert not tr.admits(stranger, 1.0)
    assert tr.admits(vehicle, 1.0)
    tr.pin(vehicle, 1.5)
    assert not tr.admits(stranger, 3.4)
    assert tr.admits(stranger, 3.6)  # 2.1 s of silence from the pinned vehicle
    out = UdpTransport("127.0.0.1", 14580, listen=False)
    out.pin(stranger, 0.0)
    assert out.peer == ("127.0.0.1", 14580)  # udpout: a fixed peer, never moved


def test_garbage_and_other_systems_never_pin_the_vehicle_link(tmp_path: Path) -> None:
    """Over real UDP: a stranger's garbage and frames of another system id reach the daemon
    first; the reply address stays unknown until the vehicle speaks, then it is the
    vehicle's, and the stranger's later datagrams are refused by address and counted."""
    from companion.daemon import Daemon

    cfg = dataclasses.replace(
        CFG,
        link=dataclasses.replace(CFG.link, vehicle=f"udpin:127.0.0.1:{free_udp_port()}"),
        daemon=dataclasses.replace(CFG.daemon, log_dir=str(tmp_path)),
    )
    other = M.MAVLink(None, srcSystem=42, srcComponent=1)
    vehicle = M.MAVLink(None, srcSystem=1, srcComponent=1)

    async def attack() -> tuple[Daemon, list[tuple[str, int] | None]]:
        import socket

        peers: list[tuple[str, int] | None] = []
        async with Daemon(cfg, tmp_path) as d:
            tr = d._vehicle
            assert isinstance(tr, UdpTransport) and tr._tr is not None
            port = tr._tr.get_extra_info("sockname")[1]
            s_bad = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s_bad.bind(("127.0.0.2", 0))
            s_veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s_veh.bind(("127.0.0.1", 0))
            for data in (os.urandom(40), _heartbeat(other), _heartbeat(vehicle)[:-3]):
                s_bad.sendto(data, ("127.0.0.1", port))
            await asyncio.sleep(0.2)
            peers.append(tr.peer)
            s_veh.sendto(_heartbeat(vehicle), ("127.0.0.1", port))
            await asyncio.sleep(0.2)
            peers.append(tr.peer)
            for _ in range(5):
                s_bad.sendto(_heartbeat(vehicle), ("127.0.0.1", port))
            await asyncio.sleep(0.2)
            peers.append(tr.peer)
            peers.append(s_veh.getsockname())
            s_bad.close()
            s_veh.close()
        return d, peers

    d, peers = asyncio.run(attack())
    assert peers[0] is None
    assert peers[1] == peers[3] and peers[2] == peers[3]
    rejected = d.core.decoder.rejected
    assert rejected["datagram from an address other than the pinned peer"] == 5
    assert rejected["truncated frame"] >= 1


def test_signing_timestamps_monotonic_across_restarts(tmp_path: Path) -> None:
    store = tmp_path / "signing-timestamp"
    first = SigningClock(store)
    t1 = first.start()
    used = t1 + 123_456  # a run that signed frames ahead of the wall clock, then crashed
    first.reserve(used)
    t2 = SigningClock(store).start()
    assert t2 > used
    assert t2 >= wall_timestamp() - 100_000
    store.write_text("not a number")
    assert SigningClock(store).start() >= wall_timestamp() - 100_000


def test_key_files_and_secret_settings_are_refused_clearly(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"link\.signing_key: .*link\.signing_key_file"):
        load_section(CompanionConfig, {"link": {"signing_key": "00" * 32}})
    with pytest.raises(ConfigError, match="MAVSDK has no MAVLink signing"):
        load_section(CompanionConfig, {"link": {"signing_key_file": "k", "backend": "mavsdk"}})
    with pytest.raises(ConfigError) as exc:
        load_section(CompanionConfig, {"mqtt": {"password": 12345678}})
    assert "mqtt.password" in str(exc.value) and "12345678" not in str(exc.value)
    bad = tmp_path / "bad.key"
    bad.write_text("zz" * 32)
    with pytest.raises(ConfigError, match=r"bad\.key must be 32 raw bytes or 64 hex") as e2:
        read_signing_key(bad)
    assert "zz" not in str(e2.value)


@pytest.mark.slow
def test_secrets_never_written_by_lockstep_sitl_replay_or_analyze(tmp_path: Path) -> None:
    """A canary password and a canary key: not in any byte of the flight log, the written
    configuration, the replay's and the analysis' outputs, nor their stdout/stderr."""
    key_file, key = _key_file(tmp_path / "keys")
    cfg = dataclasses.replace(
        _signed(CFG, key_file),
        mqtt=MqttConfig(username="companion-1", password=CANARY_PASSWORD),
    )
    out = tmp_path / "out"
    sc = load_scenario(SCENARIOS / "head_on.toml")
    Lockstep(sc, cfg, out).run(6.0)
    write_toml(cfg, out / "companion.toml")
    assert load_config(out / "companion.toml").mqtt.password == ""
    # a campaign whose companion configuration carries the password and the key file
    secret_toml = tmp_path / "keys" / "secret.toml"
    secret_toml.write_text(
        (ROOT / "configs" / "companion.toml")
        .read_text()
        .replace('password = ""', f'password = "{CANARY_PASSWORD}"')
        .replace('username = ""', 'username = "companion-1"')
    )
    spec = tmp_path / "keys" / "spec.toml"
    spec.write_text(
        (ROOT / "configs" / "campaigns" / "certificate.toml")
        .read_text()
        .replace('config = "../companion.toml"', 'config = "secret.toml"')
        .replace("encounters = 300", "encounters = 1")
    )
    assert load_config(secret_toml).mqtt.password == CANARY_PASSWORD
    procs = [
        subprocess.run(
            [sys.executable, "-m", "companion", *args],
            capture_output=True,
            check=False,
            cwd=ROOT,
        )
        for args in (
            ["analyze", str(out / "companion.mcap"), "--out", str(out / "analysis")],
            ["replay", str(out / "companion.mcap"), "--out", str(out / "replay")],
            ["campaign", "--spec", str(spec), "--replay", "0", "--out", str(out / "campaign")],
        )
    ]
    for p in procs:
        assert p.returncode == 0, p.stderr.decode()[-2000:]
    assert (out / "replay" / "replay.mcap").exists()
    secrets = [CANARY_PASSWORD.encode(), key, key.hex().encode()]
    assert _secrets_absent(out, secrets) == []
    for p in procs:
        assert not any(s in p.stdout + p.stderr for s in secrets)


# -- real time, two processes over UDP ---------------------------------------------------------
@pytest.fixture
def canary_broker(tmp_path: Path) -> Iterator[Mosquitto]:
    with Mosquitto(
        tmp_path / "broker", users={"companion-1": CANARY_PASSWORD}, acl=COMPANION_ACL
    ) as b:
        yield b


@pytest.mark.slow
def test_signed_flight_under_udp_attack_stays_offboard_and_separated(
    tmp_path: Path, canary_broker: Mosquitto
) -> None:
    """Hostile datagrams (random bytes, mutated and truncated frames, frames of other
    systems, unsigned and wrongly signed frames claiming the vehicle's id) at 500 Hz from a
    second address, from before the companion has pinned its vehicle to the end of a
    signed head-on flight with the MQTT link up on a canary password."""
    key_file, key = _key_file(tmp_path / "keys")
    cfg = dataclasses.replace(
        _signed(CFG, key_file),
        mqtt=MqttConfig(
            enabled=True,
            port=canary_broker.port,
            client_id="companion-1",
            username="companion-1",
            password=CANARY_PASSWORD,
        ),
    )
    out = tmp_path / "flight"
    res = run_udp_fuzz(cfg, SCENARIOS / "head_on.toml", out, 36_000, 500.0, seed=3, delay_s=0.0)
    assert res["cases"] == 36_000
    assert res["offboard_share_during_attack"] >= 0.99
    assert res["offboard_losses"] == 0
    assert res["violations"] == 0 and res["reached_goal"]
    assert res["setpoints_received_by_vehicle"] >= 0.99 * res["setpoints_sent"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sim_counters"]["rejected"] == {}  # the vehicle accepted every setpoint
    assert summary["counters"]["mqtt"]["connects"] >= 1  # the canary password was used
    assert (
        _secrets_absent(tmp_path / "flight", [CANARY_PASSWORD.encode(), key, key.hex().encode()])
        == []
    )


@pytest.mark.slow
def test_wrong_signing_key_is_refused_both_ways(tmp_path: Path) -> None:
    key_file, _ = _key_file(tmp_path, "companion.key")
    sim_key, _ = _key_file(tmp_path, "vehicle.key")
    text = (SCENARIOS / "head_on.toml").read_text()
    scenario_path = tmp_path / "short.toml"
    scenario_path.write_text(
        "\n".join(
            "duration_s = 6.0" if ln.startswith("duration_s") else ln for ln in text.splitlines()
        )
        + "\n"
    )
    out = tmp_path / "flight"
    summary = run_realtime(
        load_scenario(scenario_path),
        scenario_path,
        _signed(CFG, key_file),
        out,
        sim_signing_key_file=str(sim_key),
    )
    # Nothing of the vehicle's proved itself, so no reply address was pinned: the companion
    # sent nothing at all, and the vehicle accepted no setpoint.
    assert summary["sim_counters"]["setpoints"] == 0
    assert summary["sim_counters"]["received"] == {}
    assert summary["counters"]["rejected_mavlink"]["unsigned or badly signed frame"] > 0
    assert summary["ticks_commanding"] == 0
    assert (
        "unsigned or badly signed frame (wrong signing key?)" in (out / "companion.log").read_text()
    )
