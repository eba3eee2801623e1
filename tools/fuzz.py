"""`companion fuzz`: hostile MAVLink input against the companion's decoder and tick.

A `CompanionCore` is brought to the commanding state by a valid vehicle stream (armed
heartbeat, EKF origin, own position); then each case feeds it one hostile input — random
bytes, a valid frame mutated (bit flips, truncation, splices), or a well-formed message
with hostile field values (NaN, ±inf, type extremes, latitude/longitude out of range, ICAO
0 / own / 24-bit+, tslc huge, receive time going backwards, floods of 10 000 messages in
one second) — and ticks. A case fails when anything raises (a crash) or a setpoint leaves
with a non-finite or out-of-limit velocity (a bad setpoint). Rejections are counted by
the reasons the decoder and the estimator give. Deterministic for a seed.

`run_udp_fuzz` (`companion fuzz --udp`) attacks a running daemon through its socket from a
second address while `sim-bridge` flies it, and measures what the vehicle sees.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import random
import socket
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as M

from companion.config import CompanionConfig, LinkConfig
from companion.link.px4 import Mode
from companion.runtime import CompanionCore

_F = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 0.0, -0.0, 1e-45, 1e9, -1e9]
_I32 = [-(2**31), 2**31 - 1, 0, -1, 1, 900_000_000, -900_000_000, 1_810_000_000]
_U32 = [0, 1, 2**32 - 1, 0xFFFFFF, 0x1000000, 0xABCDEF]
_U16 = [0, 1, 65535, 36000, 32767]
_I16 = [-32768, 32767, 0, -1]
_U8 = [0, 1, 255, 19, 127]
KINDS = (
    "bytes", "mutated", "adsb", "adsb", "remote_id", "utm", "local", "global", "origin",
    "heartbeat", "forged", "backwards", "flood",
)  # fmt: skip


@dataclass
class FuzzResult:
    cases: int = 0
    crashes: int = 0
    bad_setpoints: int = 0
    setpoints: int = 0
    elapsed_s: float = 0.0
    kinds: Counter[str] = field(default_factory=Counter)
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)
    first_crash: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {
            "cases": self.cases,
            "crashes": self.crashes,
            "bad_setpoints": self.bad_setpoints,
            "setpoints_checked": self.setpoints,
            "elapsed_s": self.elapsed_s,
            "cases_by_kind": dict(self.kinds),
            "rejected": self.rejected,
            "first_crash": self.first_crash,
        }


class HostileInputs:
    """Hostile MAVLink datagrams, deterministic for a seed: what an attacker without the
    signing key can send (including frames that claim the vehicle's system id, and frames
    with a signature block made with a wrong key and a far-future timestamp)."""

    def __init__(self, link: LinkConfig, seed: int) -> None:
        self.rng = random.Random(seed)
        self.t = 0.0
        self.vehicle = M.MAVLink(
            None, srcSystem=link.vehicle_sysid, srcComponent=link.vehicle_compid
        )
        self.other = M.MAVLink(None, srcSystem=42, srcComponent=1)
        self.forger = M.MAVLink(
            None, srcSystem=link.vehicle_sysid, srcComponent=link.vehicle_compid
        )
        self.forger.signing.secret_key = bytes(32)
        self.forger.signing.sign_outgoing = True
        self.forger.signing.timestamp = 2**47

    def _packet(self, msg: Any, mav: M.MAVLink | None = None) -> bytes:
        return bytes(msg.pack(mav or self.vehicle))

    def _vehicle_frames(self) -> list[bytes]:
        v = self.vehicle
        armed = M.MAV_MODE_FLAG_SAFETY_ARMED | M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return [
            self._packet(v.heartbeat_encode(2, 12, armed, Mode.OFFBOARD.custom_mode, 4)),
            self._packet(v.gps_global_origin_encode(473977420, 85455940, 488000, 0)),
            self._packet(v.extended_sys_state_encode(0, M.MAV_LANDED_STATE_IN_AIR)),
            self._packet(
                v.local_position_ned_encode(
                    int(self.t * 1000) % 2**32, 0.0, 0.0, -50.0, 1.0, 0.0, 0.0
                )
            ),
        ]

    def _adsb(self) -> bytes:
        r = self.rng
        msg = self.other.adsb_vehicle_encode(
            r.choice([*_U32, r.randrange(2**32)]) & 0xFFFFFFFF,
            r.choice([*_I32, 473977420 + r.randrange(-100000, 100000)]),
            r.choice([*_I32, 85455940 + r.randrange(-100000, 100000)]),
            r.choice([0, 1, 2, 255]),
            r.choice([*_I32, 538000]),
            r.choice(_U16),
            r.choice(_U16),
            r.choice(_I16),
            b"FUZZ",
            r.choice(_U8),
            r.choice([0, 1, 255]),
            r.choice([0xFFFF, 0x1FF, 0, r.randrange(65536)]),
            r.choice(_U16),
        )
        return self._packet(msg, self.other)

    def _remote_id(self) -> bytes:
        r = self.rng
        msg = self.other.open_drone_id_location_encode(
            0,
            0,
            list(r.choice([bytes(20), b"FUZZ".ljust(20, b"\0"), r.randbytes(20)])),
            r.choice(_U8),
            r.choice([*_U16, 9000]),
            r.choice([*_U16, 1200]),
            r.choice([*_I16, 6300]),
            r.choice([*_I32, 473977420 + r.randrange(-100000, 100000)]),
            r.choice([*_I32, 85455940 + r.randrange(-100000, 100000)]),
            r.choice([*_F, -1000.0, 538.0]),
            r.choice([*_F, -1000.0, 538.0]),
            r.choice(_U8),
            r.choice([*_F, -1000.0]),
            r.choice(_U8),
            r.choice(_U8),
            r.choice(_U8),
            r.choice(_U8),
            r.choice([*_F, 65535.0, 3599.9, r.uniform(0.0, 3600.0)]),
            r.choice(_U8),
        )
        return self._packet(msg, self.other)

    def _utm(self) -> list[bytes]:
        """UTM_GLOBAL_POSITION with hostile fields, and a BASIC_ID naming a Remote ID track."""
        r = self.rng
        ident = list(r.choice([bytes(20), b"FUZZ".ljust(20, b"\0"), r.randbytes(20)]))
        msg = self.other.utm_global_position_encode(
            r.choice([0, 2**64 - 1, 1_800_000_000 * 10**6, r.randrange(2**64)]),
            ident[:18],
            r.choice([*_I32, 473977420 + r.randrange(-100000, 100000)]),
            r.choice([*_I32, 85455940 + r.randrange(-100000, 100000)]),
            r.choice([*_I32, 538_000]),
            r.choice(_I32),
            r.choice(_I16),
            r.choice(_I16),
            r.choice(_I16),
            r.choice(_U16),
            r.choice(_U16),
            r.choice(_U16),
            r.choice(_I32),
            r.choice(_I32),
            r.choice(_I32),
            r.choice(_U16),
            r.choice(_U8),
            r.choice([*_U8, 0x7F, 0x0F]),
        )
        basic = self.other.open_drone_id_basic_id_encode(
            0, 0, ident, r.choice(_U8), r.choice(_U8), list(r.randbytes(20))
        )
        return [self._packet(msg, self.other), self._packet(basic, self.other)]

    def _local(self) -> bytes:
        r = self.rng
        vals = [r.choice([*_F, r.uniform(-1e3, 1e3)]) for _ in range(6)]
        return self._packet(self.vehicle.local_position_ned_encode(r.choice(_U32), *vals))

    def _global(self) -> bytes:
        r = self.rng
        msg = self.other.global_position_int_encode(
            r.choice(_U32),
            r.choice([*_I32, 473977420]),
            r.choice([*_I32, 85455940]),
            r.choice(_I32),
            r.choice(_I32),
            r.choice(_I16),
            r.choice(_I16),
            r.choice(_I16),
            r.choice(_U16),
        )
        return self._packet(msg, self.other)

    def _origin(self) -> bytes:
        r = self.rng
        msg = self.vehicle.gps_global_origin_encode(
            r.choice(_I32), r.choice(_I32), r.choice(_I32), 0
        )
        return self._packet(msg)

    def _heartbeat(self) -> bytes:
        r = self.rng
        msg = self.vehicle.heartbeat_encode(
            r.choice(_U8), r.choice(_U8), r.choice(_U8), r.choice(_U32), r.choice(_U8)
        )
        return self._packet(msg)

    def _mutated(self) -> bytes:
        r = self.rng
        pkt = bytearray(r.choice([self._adsb(), self._local(), *self._vehicle_frames()]))
        op = r.randrange(4)
        if op == 0:
            for _ in range(r.randint(1, 4)):
                pkt[r.randrange(len(pkt))] ^= 1 << r.randrange(8)
        elif op == 1:
            pkt = pkt[: r.randrange(1, len(pkt))]
        elif op == 2:
            pkt += r.choice(self._vehicle_frames())[: r.randrange(1, 20)]
        else:
            pkt = pkt + pkt
        return bytes(pkt)

    def _forged(self) -> bytes:
        r = self.rng
        vals = [r.uniform(-1e3, 1e3) for _ in range(6)]
        return self._packet(
            self.forger.local_position_ned_encode(r.choice(_U32), *vals), self.forger
        )

    def case(self, kinds: Sequence[str] = KINDS) -> tuple[str, list[bytes], float]:
        """(kind, datagrams, receive-time step) of one random case of `kinds`."""
        r = self.rng
        kind = r.choice(kinds)
        if kind == "forged":
            return kind, [self._forged()], 0.02
        if kind == "bytes":
            return kind, [r.randbytes(r.randrange(0, 300))], 0.02
        if kind == "mutated":
            return kind, [self._mutated()], 0.02
        if kind == "adsb":
            return kind, [self._adsb()], 0.02
        if kind == "remote_id":
            return kind, [self._remote_id()], 0.02
        if kind == "utm":
            return kind, self._utm(), 0.02
        if kind == "local":
            return kind, [self._local()], 0.02
        if kind == "global":
            return kind, [self._global()], 0.02
        if kind == "origin":
            return kind, [self._origin()], 0.02
        if kind == "heartbeat":
            return kind, [self._heartbeat()], 0.02
        if kind == "backwards":
            return kind, [self._adsb(), *self._vehicle_frames()], -r.uniform(0.1, 100.0)
        return kind, [self._adsb() for _ in range(10_000)], 1.0 / 10_000


class Harness(HostileInputs):
    """One companion core under attack; `feed` returns whether the case was clean."""

    def __init__(self, cfg: CompanionConfig, seed: int) -> None:
        super().__init__(cfg.link, seed)
        self.cfg = cfg
        self.core = CompanionCore(cfg)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.setpoints = 0
        self._valid_stream(2.0)

    def _valid_stream(self, seconds: float) -> None:
        for _ in range(int(seconds * 10)):
            self.t += 0.1
            for pkt in self._vehicle_frames():
                self.core.handle_vehicle(pkt, self.t)
            self.core.tick(self.t)

    def _check(self, packets: list[bytes]) -> int:
        bad = 0
        lim = self.cfg.vehicle
        for pkt in packets:
            msg = self.parser.parse_char(pkt)
            if msg is None or msg.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
                continue
            vx, vy, vz = msg.vx, msg.vy, msg.vz
            ok = all(math.isfinite(x) for x in (vx, vy, vz))
            ok = ok and math.hypot(vx, vy) <= lim.speed_hor_max_mps * (1 + 1e-6)
            ok = ok and abs(vz) <= lim.speed_vert_max_mps * (1 + 1e-6)
            bad += not ok
            self.setpoints += 1
        return bad

    def feed(self, datagrams: list[bytes], dt: float) -> int:
        """Deliver one case and tick; the number of bad setpoints (raises on a crash)."""
        bad = 0
        for i, data in enumerate(datagrams):
            self.t += dt
            self.core.handle_vehicle(data, self.t)
            if i % 200 == 199:  # a flood is spread over the ticks it arrives in
                bad += self._check(self.core.tick(self.t).packets)
        for pkt in self._vehicle_frames():  # the vehicle keeps talking
            self.core.handle_vehicle(pkt, self.t)
        bad += self._check(self.core.tick(self.t).packets)
        return bad


def run_fuzz(cfg: CompanionConfig, cases: int, seed: int = 0) -> FuzzResult:
    """`cases` hostile inputs; a fresh harness after every 500 (and after a crash)."""
    res = FuzzResult()
    t0 = time.perf_counter()
    harness = Harness(cfg, seed)
    for k in range(cases):
        if k and k % 500 == 0:
            _merge(res, harness)
            harness = Harness(cfg, seed * 1_000_003 + k)
        kind, datagrams, dt = harness.case()
        res.kinds[kind] += 1
        res.cases += 1
        try:
            res.bad_setpoints += harness.feed(datagrams, dt)
        except Exception as exc:  # a crash of the companion is what this counts
            res.crashes += 1
            res.first_crash = res.first_crash or f"{kind}: {type(exc).__name__}: {exc}"
            _merge(res, harness)
            harness = Harness(cfg, seed * 1_000_003 + k + 1)
    _merge(res, harness)
    res.elapsed_s = time.perf_counter() - t0
    return res


def _merge(res: FuzzResult, h: Harness) -> None:
    res.setpoints += h.setpoints
    h.setpoints = 0
    c = h.core.counters()
    for key in ("rejected_mavlink", "rejected_reports"):
        into = res.rejected.setdefault(key, {})
        for reason, n in c[key].items():
            into[reason] = into.get(reason, 0) + n
    h.core.decoder.rejected.clear()
    h.core.bank.rejected.clear()


# Over a socket the receive time is not the attacker's to choose (no "backwards"), and the
# attack rate itself is the flood.
UDP_KINDS = tuple(k for k in KINDS if k not in ("backwards", "flood"))
_WARMUP_S = 6.0  # the companion takes OFFBOARD before the attack starts


class UdpAttack:
    """`cases` hostile datagrams at `rate_hz` from `source_host` (a second loopback
    address) to a running companion, sent from a thread while the flight goes on."""

    def __init__(
        self,
        link: LinkConfig,
        target: tuple[str, int],
        cases: int,
        rate_hz: float,
        seed: int,
        delay_s: float = _WARMUP_S,
        source_host: str = "127.0.0.2",
    ) -> None:
        self.inputs = HostileInputs(link, seed)
        self.target, self.cases, self.rate_hz, self.delay_s = target, cases, rate_hz, delay_s
        self.source_host = source_host
        self.kinds: Counter[str] = Counter()
        self.datagrams = 0
        self.t_start_unix_s = math.nan
        self.t_end_unix_s = math.nan
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-attack", daemon=True)

    def _socket(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.source_host, 0))
        except OSError:
            sock.bind(("127.0.0.1", 0))  # another port of the same address: still a stranger
        return sock

    def _run(self) -> None:
        if self._stop.wait(self.delay_s):
            return
        sock = self._socket()
        self.t_start_unix_s = time.time()
        t0 = time.monotonic()
        sent = 0
        while sent < self.cases and not self._stop.is_set():
            due = int((time.monotonic() - t0) * self.rate_hz) + 1
            while sent < min(due, self.cases):
                kind, datagrams, _ = self.inputs.case(UDP_KINDS)
                self.kinds[kind] += 1
                for data in datagrams:
                    with contextlib.suppress(OSError):  # a refused send is not our result
                        sock.sendto(data, self.target)
                    self.datagrams += 1
                sent += 1
            self._stop.wait(0.005)
        self.t_end_unix_s = time.time()
        sock.close()

    def __enter__(self) -> UdpAttack:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)


def offboard_share(truth_csv: Path, t0_unix_s: float, t1_unix_s: float) -> float:
    """Share of the vehicle's ground-truth samples in OFFBOARD between two wall-clock times,
    counted from its first OFFBOARD sample (before it, the companion had not taken control
    yet); NaN if it never reached OFFBOARD in the window."""
    t, offboard = [], []
    with truth_csv.open() as fh:
        for r in csv.DictReader(fh):
            if r["id"] == "own":
                t.append(float(r["t_unix_s"]))
                offboard.append(r["mode"] == "OFFBOARD")
    ta, ob = np.asarray(t), np.asarray(offboard, dtype=bool)
    first = ta[ob][0] if ob.any() else math.inf
    window = (ta >= max(t0_unix_s, first)) & (ta <= t1_unix_s)
    return float(np.mean(ob[window])) if window.any() else math.nan


def run_udp_fuzz(
    cfg: CompanionConfig,
    scenario_path: Path,
    out: Path,
    cases: int,
    rate_hz: float,
    seed: int = 0,
    delay_s: float = _WARMUP_S,
) -> dict[str, Any]:
    """`sim-bridge` flies `companion run` (offboard requested) in real time while
    `UdpAttack` sends `cases` hostile datagrams at `rate_hz` to the companion's port from a
    second address, from `delay_s` after start (0: before the companion has pinned its
    vehicle). The figures that matter: the vehicle's OFFBOARD share during the attack, the
    setpoints it received against those the companion sent, true separation."""
    from sim_bridge.scenario import load_scenario

    from .sitl import run_realtime

    scenario = load_scenario(scenario_path)
    attack_s = cases / rate_hz
    scenario = dataclasses.replace(
        scenario, duration_s=max(scenario.duration_s, delay_s + attack_s + 3.0)
    )
    attacks: list[UdpAttack] = []

    def attack(target: tuple[str, int]) -> UdpAttack:
        attacks.append(UdpAttack(cfg.link, target, cases, rate_hz, seed, delay_s))
        return attacks[-1]

    summary = run_realtime(scenario, scenario_path, cfg, out, attack=attack)
    a = attacks[0]
    counters = summary.get("counters", {})
    sim = summary.get("sim_counters", {})
    res = {
        "cases": sum(a.kinds.values()),
        "datagrams": a.datagrams,
        "rate_hz": rate_hz,
        "attack_s": a.t_end_unix_s - a.t_start_unix_s,
        "cases_by_kind": dict(a.kinds),
        "offboard_share_during_attack": offboard_share(
            out / "truth.csv", a.t_start_unix_s, a.t_end_unix_s
        ),
        "offboard_losses": sim.get("offboard_losses"),
        "setpoints_sent": counters.get("setpoints_sent"),
        "setpoints_received_by_vehicle": sim.get("setpoints"),
        "violations": summary["violations"],
        "min_true_separation_m": summary["min_true_separation_m"],
        "r_min_m": summary["r_min_m"],
        "reached_goal": summary["reached_goal"],
        "rejected_mavlink": counters.get("rejected_mavlink", {}),
        "exit_codes": summary.get("exit_codes", {}),
        "signing": bool(cfg.link.signing_key_file),
    }
    (out / "fuzz_udp.json").write_text(json.dumps(res, indent=2) + "\n")
    return res
