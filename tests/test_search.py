"""Falsification search: the encounter space is the generator's, the search finds the bad."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.cli import main
from tests.conftest import ROOT
from tools.campaign import BORN_OUTSIDE, TOO_CLOSE, impossible, load_spec, run_method
from tools.search import (
    _INVALID_SCORE,
    DIMENSIONS,
    Flight,
    SearchResult,
    VectorDraws,
    _evaluate,
    encounter_at,
    flown_score,
    search,
    summary,
)

SMALL = ROOT / "configs" / "campaigns" / "small.toml"


def test_a_point_is_one_deterministic_encounter_inside_the_envelope() -> None:
    spec, _ = load_spec(SMALL)
    a, b = [0.2] * DIMENSIONS, [0.2] * DIMENSIONS
    b[3] = 0.9
    assert encounter_at(spec, a) == encounter_at(spec, a)
    assert encounter_at(spec, a) != encounter_at(spec, b)
    for x in ([0.0] * DIMENSIONS, [1.0] * DIMENSIONS, [0.5] * DIMENSIONS):
        assert encounter_at(spec, x).in_envelope  # the draws map into the spec's ranges
    lo = VectorDraws([0.0, 1.0, 0.25])
    assert (lo.uniform(2.0, 4.0), lo.uniform(2.0, 4.0), lo.uniform(2.0, 4.0)) == (2.0, 4.0, 2.5)
    pick = VectorDraws([0.1, 0.9])
    assert (pick.choice(3, p=[0.5, 0.25, 0.25]), pick.choice(["a", "b"])) == (0, "b")


@pytest.mark.slow
def test_search_finds_a_violation_of_a_weakened_configuration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The companion without its uncertainty bound (raw reports, b = 0) loses separation in
    some encounters; the search finds one within 24 flights, and its replay agrees."""
    spec, cfg = load_spec(SMALL)
    spec = dataclasses.replace(spec, classes={"head_on": 1.0, "crossing": 1.0})
    weak = dataclasses.replace(
        cfg, estimator=dataclasses.replace(cfg.estimator, kind="raw", bound="none")
    )
    res = search(spec, weak, "ours", budget=24, seed=3, workers=2, popsize=8)
    assert len(res.flights) == 24
    worst = res.worst
    assert worst.in_envelope and worst.min_sep_ratio < 1.0, [f.min_sep_ratio for f in res.flights]
    curve = res.best_so_far()
    assert curve == sorted(curve, reverse=True) and curve[-1] == worst.score
    again = run_method(encounter_at(spec, worst.x), weak, "ours")  # deterministic
    assert again["min_sep_ratio"] == pytest.approx(worst.min_sep_ratio, rel=1e-12)


@pytest.mark.slow
def test_search_command_writes_the_worst_and_its_replay(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec_args = ["campaign", "--spec", str(SMALL), "--out", str(tmp_path)]
    assert main([*spec_args, "--search", "--budget", "6", "--method", "cpa_switch"]) == 0
    doc = json.loads((tmp_path / "search-cpa_switch.json").read_text())
    assert doc["flights"] == 6 and len(doc["best_so_far"]) == 6
    assert "--replay-search" in doc["replay"]
    page = tmp_path / "results.md"  # `companion results` prints it with its provenance
    assert main(["results", str(tmp_path / "search-cpa_switch.json"), "--out", str(page)]) == 0
    text = page.read_text()
    assert doc["provenance"]["command"] in text and doc["provenance"]["code"] in text
    row = next(line for line in text.splitlines() if line.startswith("| cpa_switch |"))
    assert f"| {doc['worst']['class']} |" in row and "| 6 |" in row
    capsys.readouterr()
    found = tmp_path / "search-cpa_switch.json"
    out = tmp_path / "replay"
    replay = ["campaign", "--spec", str(SMALL), "--replay-search", str(found), "--out", str(out)]
    assert main(replay) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["min_sep_ratio"] == pytest.approx(doc["worst"]["min_sep_ratio"], rel=1e-9)
    assert Path(row["logs"]["flight_log"]).exists()


def test_a_point_that_cannot_happen_is_scored_invalid_and_never_the_worst() -> None:
    """An overtaking point whose intruder starts too close to react to, or is first reported
    outside its certificate, is not flown: its
    score lies above every flown point's (even an infinite ratio outside the envelope), the
    worst found is a flown point, and the summary counts it."""
    spec, cfg = load_spec(SMALL)
    spec = dataclasses.replace(spec, classes={"overtaking": 1.0})
    g = np.random.default_rng(0)
    x = next(
        p
        for p in (tuple(g.uniform(size=DIMENSIONS)) for _ in range(200))
        if encounter_at(spec, p, cfg).invalid is not None
    )
    assert encounter_at(spec, x).invalid is None  # not checked without the configuration
    bad = _evaluate((spec, cfg, "ours", tuple(float(v) for v in x)))
    assert bad.invalid in (TOO_CLOSE, BORN_OUTSIDE) and math.isnan(bad.min_sep_ratio)
    why = impossible(encounter_at(spec, x), cfg)
    assert why is not None and why[0] == bad.invalid and why[1] > 0.0
    assert bad.score == _INVALID_SCORE + why[1]  # graded by its shortfall
    assert bad.score > _INVALID_SCORE > flown_score(math.inf, False) > flown_score(50.0, True)
    ok = Flight((0.5,) * DIMENSIONS, flown_score(50.0, True), 50.0, True, "overtaking", {})
    res = SearchResult("ours", 3, [bad, ok, bad])
    assert res.worst is ok and res.invalid_reasons == {bad.invalid: 2}
    doc = summary(res, SMALL, Path("out"))
    assert doc["invalid_flights"] == 2 and doc["flights"] == 3
    assert doc["worst"]["valid"] and doc["worst"]["found_at_flight"] == 2
    assert not doc["violation_found"]
