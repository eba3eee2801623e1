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
from sim_bridge.scenario import load_scenario
from tests.conftest import ROOT, SCENARIOS, SimProcess
from tools.sitl import run_lockstep

ULOG_DIR = ROOT.parent / "shared" / "data" / "ulog"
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
    assert main(["analyze", str(ULOG_DIR / name), "--out", str(tmp_path)]) == 0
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
    assert main(["analyze", str(tlog), "--out", str(tmp_path / "r")]) == 0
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
    assert main(["analyze", str(cut_tlog), "--out", str(tmp_path / "o5")]) == 0
    if ULOG_DIR.is_dir():
        ulg = (ULOG_DIR / "sample_px4_events.ulg").read_bytes()
        cut_ulg = tmp_path / "cut.ulg"
        cut_ulg.write_bytes(ulg[: len(ulg) // 2])
        rc = main(["analyze", str(cut_ulg), "--out", str(tmp_path / "o6")])
        err = capsys.readouterr().err
        assert rc == 0 or "ULog" in err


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
