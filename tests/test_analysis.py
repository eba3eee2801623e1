"""Post-flight analysis and replay on SITL runs, real PX4 logs, pymavlink tlogs, bad files."""

from __future__ import annotations

import csv
import json
import shutil
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from companion.cli import main
from companion.config import load_config
from companion.logs.flightlog import Damage, iter_log, recompress
from sim_bridge.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS, ULOG_DIR, SimProcess
from tools.sitl import run_lockstep

CFG = load_config(ROOT / "configs" / "companion.toml")


@pytest.fixture(scope="module")
def sitl_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sitl")
    run_lockstep(load_scenario(SCENARIOS / "crossing.toml"), CFG, out)
    return out


def _min_true_separation(truth_csv: Path) -> float:
    by_t: dict[str, dict[str, np.ndarray]] = {}
    with truth_csv.open() as fh:
        for r in csv.DictReader(fh):
            by_t.setdefault(r["t_s"], {})[r["id"]] = np.array(
                [float(r["north_m"]), float(r["east_m"]), float(r["down_m"])]
            )
    return min(
        float(np.linalg.norm(v["own"] - p))
        for v in by_t.values()
        for k, p in v.items()
        if k != "own"
    )


@pytest.mark.slow
def test_report_of_sitl_run_matches_truth(
    sitl_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(
        [
            "analyze",
            str(sitl_run / "companion.mcap"),
            "--truth",
            str(sitl_run / "truth.csv"),
            "--scenario",
            str(SCENARIOS / "crossing.toml"),
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["separation_kind"] == "true"
    assert metrics["min_separation_m"] == pytest.approx(
        _min_true_separation(sitl_run / "truth.csv"), rel=1e-9
    )
    assert metrics["r_min_m"] == 10.0
    assert metrics["interventions"] >= 1 and metrics["ticks"] == 4000
    est = metrics["estimation"]["icao:C10001"]
    assert est["truth_id"] == "CROSS" and est["bound_coverage"] >= 0.99
    for name in (
        "trajectories",
        "barrier",
        "estimates",
        "separation",
        "commands",
        "interventions",
        "timing",
    ):
        assert (tmp_path / f"{name}.png").stat().st_size > 5_000, name
    page = (tmp_path / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 7 and "src='http" not in page


@pytest.mark.skipif(
    not ULOG_DIR.is_dir(), reason="shared/data/ulog (third-party PX4 logs) is not present"
)
@pytest.mark.parametrize(
    "name,setpoints", [("sample_px4_events.ulg", True), ("sample_log_small.ulg", False)]
)
def test_real_px4_logs(name: str, setpoints: bool, tmp_path: Path) -> None:
    # a PX4 log carries no r_min (and these no traffic): reported, not judged (exit 2)
    assert main(["analyze", str(ULOG_DIR / name), "--out", str(tmp_path)]) == 2
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["source"] == "ulog" and m["duration_s"] > 5
    assert ("setpoints" in m) == setpoints
    assert (
        m["neighbors"] == {}
    )  # no traffic in these logs (the empty transponder report is skipped)
    assert "vehicle_commands" in m
    assert (tmp_path / "trajectories.png").stat().st_size > 5_000


@pytest.mark.slow
def test_tlog_from_pymavlink_logging(tmp_path: Path) -> None:
    sim = SimProcess(SCENARIOS / "head_on.toml", tmp_path)
    tlog = tmp_path / "pymavlink.tlog"
    try:
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.client_port}", dialect="common")
        # pymavlink's setup_logfile() only logs on its serial/TCP receive path, not on UDP, so
        # log through its message hook, in the same format its logfile writer uses.
        conn.setup_logfile(str(tlog))

        def log_hook(c: object, msg: object) -> None:
            conn.logfile.write(struct.pack(">Q", int(time.time() * 1e6) & ~3) + msg.get_msgbuf())  # type: ignore[attr-defined]

        conn.message_hooks.append(log_hook)
        t_end = time.monotonic() + 4.0
        while time.monotonic() < t_end:
            conn.recv_match(blocking=True, timeout=0.5)
        conn.logfile.close()  # pymavlink's close() leaves its log file open
        conn.close()
    finally:
        sim.stop()
    args = ["analyze", str(tlog), "--out", str(tmp_path / "r")]
    assert main(args) == 2  # a tlog carries no r_min: reported, not judged
    assert main([*args, "--r-min", "10"]) == 0  # 4 s of head_on: the intruder far away
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert m["source"] == "tlog" and m["duration_s"] > 2.5
    assert list(m["neighbors"]) == ["icao:C0FFEE"]


def test_bad_files_give_clear_errors(
    tmp_path: Path, sitl_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert main(["analyze", str(empty), "--out", str(tmp_path / "o1")]) == 2
    assert "is empty" in capsys.readouterr().err
    text = tmp_path / "notes.txt"
    text.write_text("this is not a flight log\n" * 10)
    assert main(["analyze", str(text), "--out", str(tmp_path / "o2")]) == 2
    assert "not a companion MCAP log, a MAVLink .tlog or a PX4 .ulg" in capsys.readouterr().err
    assert main(["analyze", str(tmp_path / "missing.ulg"), "--out", str(tmp_path / "o3")]) == 2
    assert "cannot read" in capsys.readouterr().err
    # A log cut mid-record (as by kill -9): a report of what was readable, with a note.
    raw = (sitl_run / "companion.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: len(raw) // 2 + 17])
    assert main(["analyze", str(cut), "--out", str(tmp_path / "o4")]) == 0
    m = json.loads((tmp_path / "o4" / "metrics.json").read_text())
    assert 1000 < m["ticks"] < 4000
    assert any("did not exit cleanly" in n for n in m["notes"])
    tl = (sitl_run / "companion.tlog").read_bytes()
    cut_tlog = tmp_path / "cut.tlog"
    cut_tlog.write_bytes(tl[: len(tl) // 3 + 5])
    # A tlog carries no r_min: a report, but no verdict (2) unless --r-min gives one.
    assert main(["analyze", str(cut_tlog), "--out", str(tmp_path / "o5")]) == 2
    assert main(["analyze", str(cut_tlog), "--out", str(tmp_path / "o5"), "--r-min", "10"]) == 0
    m = json.loads((tmp_path / "o5" / "metrics.json").read_text())
    assert m["r_min_m"] == 10.0 and m["verdict"]["safe"] is True
    assert main(["analyze", str(cut_tlog), "--out", str(tmp_path / "o5"), "--r-min", "500"]) == 1
    if ULOG_DIR.is_dir():
        ulg = (ULOG_DIR / "sample_px4_events.ulg").read_bytes()
        cut_ulg = tmp_path / "cut.ulg"
        cut_ulg.write_bytes(ulg[: len(ulg) // 2])
        rc = main(["analyze", str(cut_ulg), "--out", str(tmp_path / "o6")])
        assert rc == 2  # no r_min (and no traffic) in a PX4 log: never judged


def test_damaged_log_is_read_around_the_damage_and_not_judged_safe(
    tmp_path: Path, sitl_run: Path
) -> None:
    """5 kB overwritten a third of the way in: the records after it are read, the loss is
    reported with where and how much, and a flight safe on what was read is not SAFE."""
    raw = bytearray((sitl_run / "companion.mcap").read_bytes())
    at = len(raw) // 3
    raw[at : at + 5000] = np.random.default_rng(7).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(raw))
    assert main(["analyze", str(sitl_run / "companion.mcap"), "--out", str(tmp_path / "a")]) == 0
    whole = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert whole["log_damage"] == []
    assert main(["analyze", str(bad), "--out", str(tmp_path / "b")]) == 2
    m = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert whole["ticks"] - 10 <= m["ticks"] < whole["ticks"]  # ~4 records lost, not 2/3
    (lost,) = m["log_damage"]
    start, end = (int(x) for x in lost.split("bytes ")[1].split(" ")[0].split("-"))
    assert start <= at and at + 5000 <= end < at + 5000 + 20_000
    assert m["verdict"]["safe"] is None and "damaged" in m["verdict"]["headline"]
    assert "SAFE" in m["verdict"]["headline"]  # what the readable part showed, said as such
    # The last 1 MB overwritten: more than an unclean exit's cut, so damage (found fast).
    tail = tmp_path / "garbage-tail.mcap"
    good = (sitl_run / "companion.mcap").read_bytes()[: -(1 << 20)]
    tail.write_bytes(good + bytes(raw[at : at + 5000]) * 210)
    assert main(["analyze", str(tail), "--out", str(tmp_path / "c")]) == 2
    m = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert m["ticks"] < whole["ticks"] and "unreadable to the end" in m["log_damage"][0]
    # A closed part recompressed as zstd chunks: the damaged chunk is lost, the rest reads.
    zst = tmp_path / "zstd.mcap"
    shutil.copy(sitl_run / "companion.mcap", zst)
    recompress(zst)
    records = sum(1 for _ in iter_log(zst))
    raw = bytearray(zst.read_bytes())
    raw[len(raw) // 3 : len(raw) // 3 + 2000] = bytes(2000)
    zst.write_bytes(bytes(raw))
    damage: list[Damage] = []
    left = sum(1 for _ in iter_log(zst, damage))
    (d,) = damage
    assert not d.tail and records // 2 < left < records


@pytest.mark.slow
def test_replay_reproduces_recorded_commands(sitl_run: Path, tmp_path: Path) -> None:
    assert main(["replay", str(sitl_run / "companion.mcap"), "--out", str(tmp_path / "same")]) == 0
    r = json.loads((tmp_path / "same" / "metrics.json").read_text())["replay"]
    assert r["same_parameters"] and r["ticks"] == 4000
    assert r["commanding_mismatches"] == 0 and r["commands_compared"] > 3900
    assert r["max_command_difference_mps"] < 1e-6
    what_if = tmp_path / "what_if.toml"
    what_if.write_text("[barrier]\nr_h_m = 25.0\nr_v_m = 25.0\n")  # r_h/r_v stays 1 (A5)
    assert (
        main(
            [
                "replay",
                str(sitl_run / "companion.mcap"),
                "--config",
                str(what_if),
                "--out",
                str(tmp_path / "other"),
            ]
        )
        == 0
    )
    r2 = json.loads((tmp_path / "other" / "metrics.json").read_text())["replay"]
    assert not r2["same_parameters"]
    assert r2["max_command_difference_mps"] > 0.5
    assert r2["replayed_min_h"] < r["replayed_min_h"]  # a bigger r_min leaves less margin
    assert (tmp_path / "other" / "replay_vs_recorded.png").stat().st_size > 5_000
    shutil.rmtree(tmp_path / "other")
