import argparse
import importlib
import json
import logging
import math
import shlex
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.cli import build_parser, main
from tests.conftest import ROOT


@pytest.mark.slow
def test_demo_writes_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "min true separation" in out and str(tmp_path) in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["min_true_separation_m"] > summary["r_min_m"]
    for name in summary["figures"]:
        assert (tmp_path / name).stat().st_size > 10_000


def test_bench_tick_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "tick", "--json", "--ticks", "30"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["provenance"]) == {"date", "machine", "command", "code"}
    rows = doc["rows"]
    qp = [r for r in rows if r["kind"] == "qp"]
    passing = [r for r in rows if r["kind"] == "pass"]
    assert {r["backend"] for r in qp} == {"piqp", "daqp"}
    assert sorted({r["n"] for r in qp}) == sorted({r["n"] for r in passing}) == [1, 2, 10, 50, 200]
    for r in qp:
        assert r["qp_share"] == 1.0
        assert 0 < r["qp_p50_us"] <= r["tick_p50_us"] <= r["tick_p99_us"]
    for r in passing:  # the nominal is safe: no QP runs
        assert r["qp_share"] == 0.0 and 0 < r["tick_p50_us"] <= r["tick_p99_us"]


def test_bench_lockstep_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "lockstep", "--json", "--duration", "6", "--top", "100"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [r["intruders"] for r in res["rows"]] == [1, 10]
    for r in res["rows"]:
        assert r["sim_per_wall"] > 1.0  # lockstep runs faster than real time
    for prof in res["profiles"].values():  # the whole byte path is in the profile
        names = " ".join(e["function"] for e in prof)
        assert "(tick)" in names and "(decode)" in names and "(step)" in names


def test_version_and_verbose_after_the_subcommand(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out.startswith("companion 0.")
    logging.getLogger("companion").setLevel(logging.NOTSET)
    # `-v` after a (nested) subcommand is accepted and turns our debug lines on, not others'
    assert main(["analyze", str(tmp_path / "none.mcap"), "--out", str(tmp_path), "-v"]) == 2
    assert logging.getLogger("companion").level == logging.DEBUG
    assert logging.getLogger("asyncio").getEffectiveLevel() >= logging.WARNING
    logging.getLogger("companion").setLevel(logging.NOTSET)


def test_bad_config_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[barrier]\nr_h_mm = 3\n")
    assert main(["demo", "--out", str(tmp_path / "o"), "--config", str(cfg)]) == 2
    assert "unknown key 'barrier.r_h_mm'" in capsys.readouterr().err


def test_bench_estimation_refuses_an_unknown_estimator(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "estimation", "--estimators", "kalman,ekf"]) == 2
    assert (
        "unknown ekf; known: nn, kalman, imm, imm_nn, filterpy_imm, kalman_hindsight"
        in capsys.readouterr().err
    )


def test_bench_estimation_takes_the_banks_settings_from_a_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--config` sets the bank's [estimator] (here a stiffer Q: most bounds grow),
    each row's kind still its own and its label naming the Q used."""
    cfg = tmp_path / "c.toml"
    cfg.write_text("[estimator]\nkind = 'nn'\nkalman_accel_psd = 50.0\n")
    runs = []
    for extra in ([], ["--config", str(cfg)]):
        argv = ["bench", "estimation", "--estimators", "kalman", "--duration", "3", "--json"]
        assert main(argv + extra) == 0
        runs.append(json.loads(capsys.readouterr().out)["rows"])
    built_in, stiff = runs
    assert len(stiff) == len(built_in) > 0
    assert {r["estimator"] for r in stiff} == {"kalman"}
    assert {r["baseline"] for r in built_in} == {"CV Kalman, true R, q = 1 (ours)"}
    assert {r["baseline"] for r in stiff} == {"CV Kalman, true R, q = 50 (ours)"}
    pairs = list(zip(stiff, built_in, strict=True))
    assert sum(s["bound_mean_m"] > b["bound_mean_m"] + 0.1 for s, b in pairs) > len(pairs) / 2


@pytest.mark.slow
def test_bench_estimation_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "estimation", "--json", "--duration", "20"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {"command", "date", "code", "machine"} <= set(doc["provenance"])
    rows = doc["rows"]
    assert {r["estimator"] for r in rows} == {
        "nn",
        "kalman",
        "imm",
        "imm_nn",
        "filterpy_imm",
        "kalman_hindsight",
    }
    assert {r["motion"] for r in rows} == {
        "straight", "turning", "figure_eight", "random_accel", "switching"
    }  # fmt: skip
    assert {r["rate_hz"] for r in rows} == {1.0, 5.0}
    for r in rows:
        assert r["rmse_m"] >= 0.0 and r["pred_err_m"] >= 0.0 and r["baseline"]
        if r["estimator"] == "filterpy_imm":  # the library baseline states no error bound
            assert all(math.isnan(r[k]) for k in ("coverage", "bound_mean_m", "tightness"))
            continue
        assert r["bound_mean_m"] > 0.0 and r["tightness"] > 0.0
        assert 0.0 <= r["coverage"] <= 1.0


def test_bench_loop_takes_the_daemons_estimator_from_a_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--config` hands the file's [estimator] to the flood bench (without: the built-in
    one). The bench's own use of it is flown only by `test_bench_loop_json` (default).
    Patched where the subcommand finds it: the installed name (the checkout's `tools` is
    the same source under another module name)."""
    bench = importlib.import_module("companion_tools.bench")
    seen: list[object] = []

    def fake_loop(*, duration_s: float, estimator: object = None) -> list[dict[str, object]]:
        seen.append(estimator)
        return []

    monkeypatch.setattr(bench, "bench_loop", fake_loop)
    monkeypatch.setattr(bench, "bench_startup", lambda: {})
    cfg = tmp_path / "c.toml"
    cfg.write_text("[estimator]\nkind = 'imm'\nimm_stay_per_s = 0.9\n")
    assert main(["bench", "loop", "--json", "--duration", "1", "--config", str(cfg)]) == 0
    assert main(["bench", "loop", "--json", "--duration", "1"]) == 0
    capsys.readouterr()
    given, built_in = seen
    assert getattr(given, "kind", None) == "imm" and getattr(given, "imm_stay_per_s", None) == 0.9
    assert built_in is None


@pytest.mark.slow
def test_bench_loop_json(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["bench", "loop", "--json", "--duration", "4"]) == 0
    res = json.loads(capsys.readouterr().out)
    rows = {r["case"]: r for r in res["rows"]}
    d = rows["daemon"]
    assert d["msgs_per_s"] > 500  # the flood really arrived
    assert d["tracks"] == 20
    assert 0 < d["tick_compute_p50_us"] <= d["tick_compute_p99_us"]
    assert d["ticks"] > 150
    assert rows["daemon + live view (10 Hz)"]["ticks"] > 150
    assert 0.0 < d["first_setpoint_s"] < 4.0  # it commanded within the run
    assert res["startup"]["plotting_imported"] == ""  # `companion run` loads no plotting
    assert res["estimator"] == "kalman" and {"command", "code", "date"} <= set(res["provenance"])
    from tools.results import render

    (tmp_path / "loop.json").write_text(json.dumps(res))
    page = render([tmp_path / "loop.json"])
    assert "## Daemon under a MAVLink flood (estimator `kalman`)" in page
    assert "| daemon | " in page and "| daemon + live view (10 Hz) | " in page


def test_bench_analyze_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "analyze", "--json", "--minutes", "0.5"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["ticks"] == 1500 and row["neighbors"] == 20
    assert row["log_mb"] > 1.0 and row["analyse_s"] > 0.0


@pytest.mark.slow
def test_sitl_exits_non_zero_when_the_vehicle_lost_separation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A script can gate on `companion sitl`: the paper's metre-scale world flown with the
    real-scale configuration (r_min 10 m) loses separation by the simulator's truth, and
    the command says so and exits 1 (it exited 0 before)."""
    root = Path(__file__).resolve().parents[1]
    args = ["sitl", "--lockstep", "--scenario", str(root / "configs" / "scenarios" / "paper.toml")]
    rc = main([*args, "--config", str(root / "configs" / "companion.toml"), "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["violations"] > 0
    assert rc == 1 and "NOT SAFE" in capsys.readouterr().out


def _subparsers(parser: argparse.ArgumentParser) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield name, child
                for sub_name, grandchild in _subparsers(child):
                    yield f"{name} {sub_name}", grandchild


def test_every_subcommand_shows_examples_that_parse() -> None:
    """Each subcommand's help ends with commands to paste; each parses, and each file of the
    checkout it names exists (outputs under out/ and the user's own flight.ulg aside)."""
    parser = build_parser()
    names = []
    for name, sub in _subparsers(parser):
        names.append(name)
        text = sub.format_help()
        assert "examples:\n" in text, f"`companion {name} --help` shows no example"
        examples = [
            line.strip() for line in text.split("examples:\n", 1)[1].splitlines()
            if line.startswith("  companion ")
        ]  # fmt: skip
        assert examples, name
        for example in examples:
            argv = shlex.split(example)[1:]
            if name != "results":  # its example leaves the glob to the shell
                parser.parse_args(argv)
            for word in argv:
                if word.startswith("configs/"):
                    assert (ROOT / word).exists(), f"{example}: {word} is not in the checkout"
    assert {"run", "sitl", "analyze", "campaign", "bench tick", "bench mqtt"} <= set(names)


def test_quiet_anywhere_leaves_errors_only(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = logging.getLogger()
    before = root.level
    try:
        assert main(["analyze", str(tmp_path / "none.mcap"), "--out", str(tmp_path), "-q"]) == 2
        assert root.level == logging.ERROR
        assert "none.mcap" in capsys.readouterr().err  # the error itself is still said
        assert main(["-v", "analyze", str(tmp_path / "x.mcap"), "--out", str(tmp_path), "-q"]) == 2
        assert "-v and -q together" in capsys.readouterr().err
    finally:
        root.setLevel(before)
        logging.getLogger("companion").setLevel(logging.NOTSET)


def test_every_option_says_what_it_does() -> None:
    parser = build_parser()
    silent = [
        (name, action.option_strings or action.dest)
        for name, sub in [("", parser), *_subparsers(parser)]
        for action in sub._actions
        if not action.help and not isinstance(action, argparse._HelpAction)
    ]
    assert silent == [], silent


def test_bench_codec_json(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["bench", "codec", "--json", "--repeats", "500"]) == 0
    res = json.loads(capsys.readouterr().out)
    rows = {r["message"]: r for r in res["rows"]}
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "ADSB_VEHICLE"} <= set(rows)
    assert all(r["pymavlink_us"] > 0 and r["fastcodec_us"] > 0 for r in rows.values())
    from tools.results import render

    (tmp_path / "codec.json").write_text(json.dumps(res))
    assert "## MAVLink decode" in render([tmp_path / "codec.json"])


@pytest.mark.slow
def test_bench_structured_json_renders_its_ratios(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """`companion bench structured --json` writes one row per case, estimator and horizon,
    and the results page sets each estimator beside the best model-based one."""
    assert main(["bench", "structured", "--json", "--duration", "30"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["bench"] == "structured"
    keys = {(r["motion"], r["horizon_s"], r["estimator"]) for r in res["rows"]}
    assert len(keys) == 3 * 3 * 6 and len(res["rows"]) == 8 * len(keys)
    from tools.results import render

    (tmp_path / "structured.json").write_text(json.dumps(res))
    page = render([tmp_path / "structured.json"])
    assert (
        "## Structured motion" in page and "/ best of kalman_hindsight, imm, filterpy_imm" in page
    )
    assert "| orbit | 3 | imm | 8 |" in page
    # The ratio is to the best model-based estimator of that motion and horizon.
    from tools.bench import MODEL_BASED, summarise_structured

    def mean(est: str) -> float:
        errs = [
            r["pred_err_m"]
            for r in res["rows"]
            if (r["motion"], r["horizon_s"]) == ("orbit", 3.0) and r["estimator"] == est
        ]
        return float(sum(errs)) / len(errs)

    row = next(
        r
        for r in summarise_structured(res["rows"])
        if (r["motion"], r["horizon_s"], r["estimator"]) == ("orbit", 3.0, "imm_nn")
    )
    assert row["vs_model_based"] == pytest.approx(mean("imm_nn") / min(map(mean, MODEL_BASED)))
