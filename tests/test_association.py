"""One aircraft, one track: cross-source association in the estimator bank.

Reports are drawn with the sources' stated noise (sim_bridge's report model); coverage is
measured against the true positions: every true aircraft must be inside some track's ball.
"""

import dataclasses

import numpy as np
import pytest

from companion.config import EstimatorConfig
from companion.core.observer import EstimatorBank
from companion.core.report import NeighborReport
from sim_bridge import intruders as im
from sim_bridge.reports import ReportGenerator
from sim_bridge.scenario import ReportModel

ADSB = ReportModel(rate_hz=1.0, pos_noise_m=6.0, vel_noise_mps=0.5, seed=1)  # ≈ 15 m accuracy
RID = ReportModel(rate_hz=1.0, pos_noise_m=12.0, vel_noise_mps=1.2, seed=2)  # ≈ 30 m accuracy


def _fly(
    aircraft: list[tuple[im.IntruderMotion, list[tuple[str, ReportModel]]]],
    duration_s: float = 120.0,
    **cfg: object,
) -> tuple[EstimatorBank, list[int], float, list[set[tuple[str, ...]]]]:
    """Fly the aircraft, each heard under the given identities; returns the bank, the track
    count per tick, the coverage (share of (tick, aircraft) inside some ball) and the set
    of `heard_as` groups seen."""
    bank = EstimatorBank(EstimatorConfig(**cfg), 1.0, 3.0)  # type: ignore[arg-type]
    gens = [
        [
            ReportGenerator(ident, model, seed_offset=10 * i + j)
            for j, (ident, model) in enumerate(ids)
        ]
        for i, (_, ids) in enumerate(aircraft)
    ]
    counts, inside, total, groups = [], 0, 0, []
    dt = 0.1
    for k in range(int(duration_s / dt) + 1):
        t = k * dt
        for (motion, _), gs in zip(aircraft, gens, strict=True):
            for g in gs:
                for rep in g.poll(t, motion.p_ned_m, motion.v_ned_mps):
                    src = rep.id.split(":")[0]
                    bank.ingest(
                        NeighborReport(
                            rep.id,
                            rep.t_s,
                            rep.p_ned_m,
                            rep.v_ned_mps,
                            rep.accuracy_m,
                            src,
                            rep.velocity_accuracy_mps,
                        ),
                        t,
                    )
        ids, est = bank.step(t)
        counts.append(len(ids))
        groups.append({tuple(bank.heard_as(i)) for i in ids})
        if t > 2.0:  # every aircraft has been heard
            for motion, _ in aircraft:
                d = np.linalg.norm(est.p_ned_m - motion.p_ned_m, axis=1)
                inside += bool(np.any(d <= est.bound_m))
                total += 1
        for motion, _ in aircraft:
            motion.step(dt)
    return bank, counts, inside / total, groups


def test_one_aircraft_on_two_sources_is_one_track_and_covered() -> None:
    turn = im.Turning(np.array([0.0, 0.0, -100.0]), 400.0, 20.0)
    bank, counts, coverage, groups = _fly([(turn, [("icao:ABC123", ADSB), ("rid:DRONE1", RID)])])
    assert counts[-1] == 1
    assert groups[-1] == {("icao:ABC123", "rid:DRONE1")}
    merged_at = next(k for k, c in enumerate(counts) if k > 30 and c == 1) * 0.1
    assert merged_at < 40.0, merged_at
    assert bank.assoc.counts["associated"] == 1
    assert not any(k.startswith("association undone") for k in bank.assoc.counts)
    assert coverage >= 0.999


@pytest.mark.parametrize("offset_m", [30.0, 60.0])
def test_two_aircraft_side_by_side_are_never_merged(offset_m: float) -> None:
    """Two aircraft flying in formation `offset_m` apart (beyond the 20 m resolution), one
    on ADS-B and one on Remote ID: the gate alone would let them merge (30 m is about 2 σ
    of the pair's innovations); the bias test must not."""
    v = np.array([15.0, 5.0, 0.0])
    a = im.Straight(np.array([0.0, 0.0, -100.0]), v)
    b = im.Straight(np.array([0.0, offset_m, -100.0]), v)
    bank, counts, coverage, _ = _fly(
        [(a, [("icao:ABC123", ADSB)]), (b, [("rid:DRONE2", RID)])], duration_s=300.0
    )
    assert min(counts[30:]) == 2
    assert bank.assoc.counts["associated"] == 0
    assert coverage >= 0.999


def test_two_aircraft_closer_than_the_resolution_stay_covered() -> None:
    """5 m apart the sources cannot tell them apart: they may be one track, and its ball
    (grown by the resolution) must then hold both."""
    v = np.array([15.0, 5.0, 0.0])
    a = im.Straight(np.array([0.0, 0.0, -100.0]), v)
    b = im.Straight(np.array([0.0, 5.0, -100.0]), v)
    _, _, coverage, _ = _fly(
        [(a, [("icao:ABC123", ADSB)]), (b, [("rid:DRONE2", RID)])], duration_s=200.0
    )
    assert coverage >= 0.999


@pytest.mark.parametrize("rid_latency_s", [0.0, 0.8])
def test_a_merge_is_undone_when_the_aircraft_part(rid_latency_s: float) -> None:
    """Two aircraft fly together (merged), then one turns away: two tracks again, also when
    the Remote ID reports are older than the track's newest ADS-B one (2 Hz, no latency)."""
    v = np.array([15.0, 0.0, 0.0])
    a = im.Straight(np.array([0.0, 0.0, -100.0]), v)
    path = np.array([[0.0, 2.0, -100.0], [900.0, 2.0, -100.0], [900.0, 900.0, -100.0]])
    b = im.Waypoints(path, 15.0, accel_max_mps2=2.0, loop=False)
    adsb = dataclasses.replace(ADSB, rate_hz=2.0)
    rid = dataclasses.replace(RID, latency_s=rid_latency_s)
    bank, counts, coverage, _ = _fly(
        [(a, [("icao:ABC123", adsb)]), (b, [("rid:DRONE2", rid)])], duration_s=120.0
    )
    assert bank.assoc.counts["associated"] >= 1
    assert any(k.startswith("association undone") for k in bank.assoc.counts)
    assert counts[-1] == 2
    assert coverage >= 0.999


def test_same_source_identities_are_never_merged() -> None:
    """Two ICAO addresses are two aircraft, however close their reports."""
    motion = im.Straight(np.array([0.0, 0.0, -100.0]), np.array([15.0, 0.0, 0.0]))
    twin = im.Straight(np.array([0.0, 0.0, -100.0]), np.array([15.0, 0.0, 0.0]))
    bank, counts, _, _ = _fly(
        [(motion, [("icao:ABC123", ADSB)]), (twin, [("icao:ABC124", ADSB)])], duration_s=60.0
    )
    assert counts[-1] == 2
    assert bank.assoc.counts["associated"] == 0


def test_association_off_keeps_one_track_per_identity() -> None:
    turn = im.Turning(np.array([0.0, 0.0, -100.0]), 400.0, 20.0)
    _, counts, coverage, _ = _fly(
        [(turn, [("icao:ABC123", ADSB), ("rid:DRONE1", RID)])], duration_s=60.0, associate=False
    )
    assert counts[-1] == 2
    assert coverage >= 0.999


def test_two_aircraft_passing_each_other_slowly_stay_covered() -> None:
    """A position-only Remote ID drone overtakes an ADS-B one at 4 m/s, passing through
    it: the innovations drift rather than sit at an offset (the trend test's case). Every
    true position stays inside a ball, and once apart they are two tracks."""
    a = im.Straight(np.array([0.0, 0.0, -100.0]), np.array([15.0, 0.0, 0.0]))
    b = im.Straight(np.array([-120.0, 3.0, -100.0]), np.array([19.0, 0.0, 0.0]))
    rid = dataclasses.replace(RID, velocity_valid=False)
    _, counts, coverage, _ = _fly(
        [(a, [("icao:ABC123", ADSB)]), (b, [("rid:DRONE2", rid)])], duration_s=90.0
    )
    assert coverage >= 0.999
    assert counts[-1] == 2  # 240 m apart at the end
