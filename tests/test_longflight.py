"""Long flights: a log that degrades while flight does not, bounded rotated logs, the
systemd watchdog fed by the control tick."""

from __future__ import annotations

import asyncio
import dataclasses
import errno
import itertools
import os
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from companion.config import load_config
from companion.logs.flightlog import (
    FlightLog,
    FlightRecorder,
    RecorderSettings,
    flight_parts,
    iter_log,
    iter_part,
    read_ticks,
)
from companion.logs.record import TickRecord
from companion.runtime import TickOutput
from sim_bridge.scenario import load_scenario
from sim_bridge.truth import read_truth
from tests.conftest import ROOT, SCENARIOS, SimProcess
from tools.sitl import sitl_config, summarise

CFG = load_config(ROOT / "configs" / "companion.toml")


def _settings(**kw: Any) -> RecorderSettings:
    base = {
        "max_part_bytes": 10**9,
        "keep_parts": 1000,
        "min_free_bytes": 0,
        "retry_s": 0.2,
        "compress": True,
    }
    return RecorderSettings(**(base | kw))


def _record(i: int) -> TickRecord:
    """A tick record whose `t_s` is its index i (read back with `_index`)."""
    return {
        "t_s": float(i),
        "own_p_ned_m": None,
        "own_v_ned_mps": None,
        "commanding": True,
        "not_ready": "",
        "u_nom_ned_mps": None,
        "u_cmd_ned_mps": None,
        "action": "pass",
        "qp_status": "not_run",
        "soft_status": "not_run",
        "solve_time_us": 0.0,
        "compute_us": 0.0,
        "reason": "",
        "violation_mps": None,
        "neighbors": [],
        "threat": None,
        "jitter_ms": 0.0,
        "events": [],
    }


def _index(record: Any) -> int:
    return int(record["t_s"])


def _wait_until(done: Any, timeout_s: float = 10.0) -> None:
    """Poll `done()` until true or `timeout_s` (the recorder's writer is a thread)."""
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        time.sleep(0.01)


def _feed(rec: FlightRecorder, n: int, pace_s: float = 0.0) -> None:
    for i in range(n):
        rec.tick(time.time_ns(), _record(i))
        rec.raw(time.time_ns() // 1000, b"\xfe\x09")  # no whole frame: nothing in the .tlog
        if pace_s:
            time.sleep(pace_s)


def test_rotation_parts_each_read_back_and_together_hold_every_tick(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path, "companion-20260101-000000", {"config": {}}, _settings(
        max_part_bytes=60_000), flush_s=0.01)  # fmt: skip
    rec.start()
    _feed(rec, 3000, pace_s=0.0002)
    rec.close({"ticks": 3000})
    parts = flight_parts(tmp_path)
    assert len(parts) >= 5 and parts == rec.parts
    seen: list[int] = []
    for k, part in enumerate(parts, 1):
        records = list(iter_part(part))
        assert records[0][0] == "/companion/meta" and records[0][1]["part"] == k
        seen += [_index(r) for topic, r in records if topic == "/companion/tick"]
    assert seen == list(range(3000))
    assert [_index(r) for r in read_ticks(parts[2])] == seen  # any part names the whole flight
    assert _compressions(parts[0]) == {"zstd"}  # closed parts are zstd chunks ...
    assert _compressions(parts[-1]) == set()  # ... the last one stays unchunked


def test_the_closing_counters_are_written_when_the_last_write_fills_the_part(
    tmp_path: Path,
) -> None:
    """Everything queued reaches the disk at close, past the part's limit: the writer never
    cycles before (flush every hour), so the one cycle at close fills the part. Rotating
    there would close it without the closing counters (a flaky failure under load before)."""
    rec = FlightRecorder(tmp_path, "companion-20260101-000000", {}, _settings(
        max_part_bytes=20_000), flush_s=3600.0)  # fmt: skip
    rec.start()
    _feed(rec, 1000)
    rec.close({"ticks": 1000})
    assert len(rec.parts) == 1 and rec.parts[0].stat().st_size > 20_000
    assert [_index(r) for r in read_ticks(rec.parts[0])] == list(range(1000))
    final = [r for topic, r in iter_log(rec.parts[0]) if topic == "/companion/meta"][-1]
    assert final["ticks"] == 1000 and final["log"]["ticks_written"] == 1000


def _compressions(path: Path) -> set[str]:
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with path.open("rb") as fh:
        return {
            r.compression
            for r in StreamReader(fh, emit_chunks=True).records
            if isinstance(r, Chunk)
        }


def test_keep_bounds_the_folder(tmp_path: Path) -> None:
    old = tmp_path / "companion-20250101-000000.mcap"
    FlightLog(old, old.with_suffix(".tlog")).close()
    os.utime(old, (1, 1))
    rec = FlightRecorder(tmp_path, "companion-20260101-000000", {}, _settings(
        max_part_bytes=20_000, keep_parts=3), flush_s=0.01)  # fmt: skip
    rec.start()
    _feed(rec, 2000, pace_s=0.0002)
    rec.close({})
    left = sorted(p.name for p in tmp_path.glob("companion-*.mcap"))
    assert len(left) == 3 and old.name not in left
    assert not old.with_suffix(".tlog").exists()
    assert rec.counters.parts_deleted == rec.counters.parts + 1 - 3


class _Disk:
    """A disk whose free space the test sets."""

    def __init__(self) -> None:
        self.free = 10**9

    def __call__(self, path: Path) -> int:
        return self.free


def test_full_disk_suspends_logging_and_resumes(tmp_path: Path) -> None:
    disk = _Disk()
    rec = FlightRecorder(
        tmp_path, "companion-20260101-000000", {}, _settings(min_free_bytes=10**6),
        flush_s=0.01, disk_free=disk,
    )  # fmt: skip
    rec.start()
    _feed(rec, 200, pace_s=0.0005)
    disk.free = 1000
    _wait_until(lambda: rec.state == "disk full")
    assert rec.state == "disk full"
    _feed(rec, 300, pace_s=0.0005)
    assert rec.notice() == "Companion log stopped: disk full"
    # The writer thread takes the 300 ticks fed while the disk is full before it returns
    # (under load it may lag the feed; ticks still queued when space returns are written).
    _wait_until(lambda: rec.counters.ticks_dropped >= 300)
    disk.free = 10**9
    time.sleep(0.5)
    _feed(rec, 100, pace_s=0.0005)
    rec.close({"ticks": 600})
    assert rec.notice() == "Companion log resumed"
    assert len(rec.parts) == 2
    written = [_index(r) for r in read_ticks(rec.parts[0])]
    c = rec.counters
    assert c.ticks_written == len(written) and c.ticks_dropped >= 300
    assert c.ticks_written + c.ticks_dropped == 600
    final = [r for topic, r in iter_log(rec.parts[-1]) if topic == "/companion/meta"][-1]
    assert final["log"]["ticks_dropped"] == c.ticks_dropped
    assert set(final["log"]["failures_by_kind"]) == {"disk full"}


def test_write_error_abandons_the_part_which_still_reads_back(tmp_path: Path) -> None:
    """An OSError from the writer itself (ENOSPC mid-record): the part is abandoned and
    reads back up to its last whole record; the next part opens after `retry_s`."""
    calls = {"n": 0}
    real_tick = FlightLog.tick

    def failing(self: FlightLog, t_ns: int, record: TickRecord) -> None:
        calls["n"] += 1
        if 150 <= calls["n"] < 160:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_tick(self, t_ns, record)

    mp = pytest.MonkeyPatch()
    mp.setattr(FlightLog, "tick", failing)
    try:
        rec = FlightRecorder(tmp_path, "companion-20260101-000000", {}, _settings(), flush_s=0.01)
        rec.start()
        _feed(rec, 400, pace_s=0.001)
        rec.close({})
    finally:
        mp.undo()
    first = [_index(r) for r in read_ticks(rec.parts[0])]
    assert first == list(range(149))
    assert set(rec.counters.reasons) == {"disk full"}
    assert len(rec.parts) == 2 and rec.counters.ticks_written + rec.counters.ticks_dropped == 400


# -- systemd ------------------------------------------------------------------------------------
@pytest.mark.slow
def test_watchdog_pings_come_from_the_tick_and_stop_when_it_blocks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from companion.daemon import Daemon
    from companion.link.transport import MemoryTransport

    path = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(path))
    server.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # pings every 0.1 s
    cfg = dataclasses.replace(CFG, daemon=dataclasses.replace(CFG.daemon, log_dir=str(tmp_path)))
    got: list[tuple[float, str]] = []

    def drain() -> None:
        while True:
            try:
                got.append((time.monotonic(), server.recv(256).decode()))
            except BlockingIOError:
                return

    async def fly() -> None:
        ours, _ = MemoryTransport.pair()
        async with Daemon(cfg, tmp_path, vehicle=ours) as d:
            real = d.core.tick
            blocked = {"done": False}

            def tick(t_s: float, jitter_ms: float = 0.0) -> TickOutput:
                if t_s > 1.0 and not blocked["done"]:
                    blocked["done"] = True
                    time.sleep(1.2)  # a stalled control loop
                return real(t_s, jitter_ms)

            d.core.tick = tick  # type: ignore[method-assign]
            for _ in range(25):
                await asyncio.sleep(0.1)
                drain()
        drain()

    try:
        asyncio.run(fly())
    finally:
        server.close()
    states = [s for _, s in got]
    assert states[0] == "READY=1" and states[-1] == "STOPPING=1"
    pings = [t for t, s in got if s == "WATCHDOG=1"]
    gaps = [b - a for a, b in itertools.pairwise(pings)]
    assert max(gaps) > 1.1  # silent while the tick was blocked: systemd would restart it
    assert sorted(gaps)[len(gaps) // 2] == pytest.approx(0.1, abs=0.04)
    assert len(pings) >= 10


# -- real time: a full disk mid-flight ---------------------------------------------------------
@pytest.mark.slow
def test_disk_full_mid_flight_keeps_commanding_and_separation(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`sim-bridge` (its own process) flies the in-process daemon over UDP; the log's
    filesystem fills after 300 kB (ENOSPC from the writer). Flight goes on: commanding on
    > 99 % of ticks once it started, zero violations by the simulator's truth; the log up
    to the failure reads back and the counters say what was dropped."""
    from companion.daemon import Daemon

    written = {"bytes": 0}
    real_tick = FlightLog.tick

    def filling(self: FlightLog, t_ns: int, record: TickRecord) -> None:
        if written["bytes"] > 300_000:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_tick(self, t_ns, record)
        written["bytes"] = self.size_bytes()

    monkeypatch.setattr(FlightLog, "tick", filling)
    text = (SCENARIOS / "head_on.toml").read_text()
    scenario_path = tmp_path / "head_on.toml"
    scenario_path.write_text(text)
    sc = load_scenario(scenario_path)
    sim = SimProcess(scenario_path, tmp_path / "sim")
    cfg = sitl_config(sc, CFG, f"udpin:127.0.0.1:{sim.client_port}", tmp_path / "log")
    records: list[TickRecord] = []

    async def fly() -> Daemon:
        async with Daemon(cfg, tmp_path / "log") as d:
            real = d.core.tick

            def tick(t_s: float, jitter_ms: float = 0.0) -> TickOutput:
                out = real(t_s, jitter_ms)
                records.append(out.record)
                return out

            d.core.tick = tick  # type: ignore[method-assign]
            await asyncio.sleep(sc.duration_s)
        return d

    try:
        daemon = asyncio.run(fly())
    finally:
        sim.stop()
    started = next(i for i, r in enumerate(records) if r["commanding"])
    after = records[started:]
    assert sum(r["commanding"] for r in after) > 0.99 * len(after)
    assert daemon.log is not None and daemon.log.state == "disk full"
    c = daemon.log.counters
    assert c.ticks_dropped > 0.5 * len(records) and c.reasons.get("disk full", 0) >= 1
    kept = read_ticks(daemon.log.parts[0])
    assert 0 < len(kept) == c.ticks_written and kept[-1]["t_s"] < records[-1]["t_s"]
    s = summarise(sc, cfg, tmp_path / "sim", None)
    assert s["violations"] == 0 and s["reached_goal"], s
    truth_csv = read_truth(sim.truth)
    t, truth = truth_csv.t_s, truth_csv.tracks
    assert len(t) > 0 and "own" in truth


def test_systemd_unit_is_notify_with_a_watchdog_and_runs_our_cli() -> None:
    import configparser
    import shlex

    from companion.cli import build_parser

    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read(ROOT / "configs" / "companion.service")
    svc = unit["Service"]
    assert svc["Type"] == "notify" and svc["Restart"] == "on-failure"
    assert float(svc["WatchdogSec"]) > 0
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].endswith("/companion")
    args = build_parser().parse_args(argv[1:])
    assert args.func.__name__ == "_cmd_run"


def test_recompress_failure_leaves_the_part_and_no_copy(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mcap.writer import Writer

    from companion.logs.flightlog import recompress

    part = tmp_path / "companion-20260101-000000.mcap"
    log = FlightLog(part)
    for i in range(50):
        log.tick(i, _record(i))
    log.close()
    before = part.read_bytes()

    def full(*args: Any, **kw: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Writer, "add_message", full)
    with pytest.raises(OSError):
        recompress(part)
    assert part.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [part.name]
