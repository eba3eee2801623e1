"""The `companion` subcommands of the evidence and analysis tools: demo, sitl, analyze,
replay, campaign, fuzz, bench."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.cli import Subparsers
from companion.errors import ConfigError

from . import CONFIGS

# The bundled flight configuration: the default of the commands that fly it.
_FLIGHT_CONFIG = str(CONFIGS / "companion.toml")

if TYPE_CHECKING:
    from companion.config import CompanionConfig, EstimatorConfig

    from .campaign import CampaignSpec


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import DEFAULT_CONFIG, DEFAULT_SCENARIO, run_demo

    out = Path(args.out)
    summary = run_demo(
        out, Path(args.config or DEFAULT_CONFIG), Path(args.scenario or DEFAULT_SCENARIO)
    )
    print(
        f"scenario {summary['scenario']}: min true separation "
        f"{summary['min_true_separation_m']:.3g} m (r_min {summary['r_min_m']:g} m), "
        f"violations {summary['violations']}, "
        + (
            f"goal reached at t = {summary['time_to_goal_s']:.1f} s"
            if summary["reached_goal"]
            else "goal not reached"
        )
    )
    print(f"report: {out.resolve()}/summary.json and {', '.join(summary['figures'])}")
    return 0


def _command() -> str:
    return "companion " + shlex.join(sys.argv[1:])


def _provenance() -> dict[str, str]:
    """Date, machine, command and code revision, for `companion results`."""
    from .campaign import provenance

    return provenance(_command())


def _cmd_bench_tick(args: argparse.Namespace) -> int:
    from companion.config import load_config

    from .bench import bench_tick, format_table

    base = load_config(Path(args.config)).filter
    rows = bench_tick(base, ticks=args.ticks, backends=args.backend or ("piqp", "daqp"))
    if args.json:
        print(json.dumps({"provenance": _provenance(), "rows": rows}, indent=2))
    else:
        print(
            format_table(
                rows,
                [
                    "backend",
                    "kind",
                    "n",
                    "ticks",
                    "qp_share",
                    "softened",
                    "tick_p50_us",
                    "tick_p99_us",
                    "qp_p50_us",
                    "qp_p99_us",
                    "overhead_ratio_p50",
                ],
            )
        )
    return 0


def _cmd_bench_lockstep(args: argparse.Namespace) -> int:
    from companion.config import load_config

    from .bench import bench_lockstep, format_table

    res = bench_lockstep(load_config(Path(args.config)), top=args.top, duration_s=args.duration)
    if args.json:
        print(json.dumps({"provenance": _provenance(), **res}, indent=2))
        return 0
    print(format_table(res["rows"], list(res["rows"][0])))
    for name, prof in res["profiles"].items() if args.top > 0 else ():
        print(f"\nprofile of {name} (cProfile, share of the profiled run; top by own time):")
        print(format_table(prof, ["function", "calls", "own_share", "cum_share"]))
    return 0


def _bank_config(parser: argparse.ArgumentParser) -> None:
    """`--config`: the estimator bank's settings from a configuration file."""
    parser.add_argument(
        "--config",
        default=None,
        help="the bank's [estimator] settings from this configuration (default: built-in)",
    )


def _estimator_config(args: argparse.Namespace) -> EstimatorConfig | None:
    """The [estimator] of `--config`, or None (the bench's built-in settings)."""
    from companion.config import load_config

    return load_config(Path(args.config)).estimator if args.config else None


def _cmd_bench_estimation(args: argparse.Namespace) -> int:
    from .bench import (
        ESTIMATORS,
        bench_estimation,
        estimation_grid,
        format_table,
        summarise_estimation,
    )

    estimators = args.estimators or ESTIMATORS
    unknown = set(estimators) - set(ESTIMATORS)
    if unknown:
        raise ConfigError(
            f"--estimators: unknown {', '.join(sorted(unknown))}; known: {', '.join(ESTIMATORS)}"
        )
    rows = bench_estimation(
        estimators=estimators,
        duration_s=args.duration,
        cases=estimation_grid(bias_m=args.bias_m),
        bias_share=args.bias_share,
        base=_estimator_config(args),
    )
    if args.json:
        print(json.dumps({"provenance": _provenance(), "rows": rows}, indent=2))
        return 0
    print(
        format_table(
            summarise_estimation(rows),
            [
                "motion",
                "rate_hz",
                "estimator",
                "cases",
                "rmse_m",
                "pred_err_m",
                "coverage",
                "bound_mean_m",
                "tightness",
            ],
        )
    )
    print(
        "(means over latency 0/0.9 s dated as the ADS-B decoder dates it, noise 0/3 m, "
        "position-only and with velocity, dropout 20 %; coverage is the worst case; "
        "filterpy_imm states no bound)"
    )
    return 0


def _cmd_sitl(args: argparse.Namespace) -> int:
    from companion.config import CompanionConfig, load_config
    from sim_bridge.scenario import load_scenario, with_autopilot

    from .sitl import run_lockstep, run_realtime

    scenario_path = Path(args.scenario)
    scenario = load_scenario(scenario_path)
    if args.autopilot:
        scenario = with_autopilot(scenario, args.autopilot)
    cfg = load_config(Path(args.config)) if args.config else CompanionConfig()
    if args.backend:
        cfg = dataclasses.replace(cfg, link=dataclasses.replace(cfg.link, backend=args.backend))
    out = Path(args.out)
    if args.lockstep and args.via_mavproxy:
        raise ConfigError("--via-mavproxy routes real UDP traffic; it has no --lockstep form")
    if args.lockstep and cfg.link.backend == "mavsdk":
        raise ConfigError(
            "--lockstep drives the pymavlink core directly; MAVSDK runs in real time only"
        )
    if args.lockstep:
        summary = run_lockstep(scenario, cfg, out)
    else:
        summary = run_realtime(scenario, scenario_path, cfg, out, via_mavproxy=args.via_mavproxy)
    print(
        f"scenario {summary['scenario']}: "
        f"min true separation {summary['min_true_separation_m']:.2f} m "
        f"(r_min {summary['r_min_m']} m), violations {summary['violations']}, "
        f"reached goal {summary['reached_goal']}, ticks {summary['ticks']}, "
        f"overruns {summary['tick_overruns']}"
    )
    print(f"summary: {(out / 'summary.json').resolve()}")
    if summary["violations"]:
        print(f"NOT SAFE: {summary['violations']} ticks below r_min (the simulator's truth)")
        return 1
    return 0


def _cmd_bench_analyze(args: argparse.Namespace) -> int:
    from .bench import bench_analyze, format_table

    row = bench_analyze(args.minutes, args.neighbors)
    if args.json:
        print(json.dumps(row, indent=2))
    else:
        print(format_table([row], list(row)))
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    import dataclasses
    import time

    from .campaign import load_spec, revision, run_campaign, run_encounter, write_outputs

    spec, cfg = load_spec(Path(args.spec))
    if args.encounters is not None:
        spec = dataclasses.replace(spec, encounters=args.encounters)
    out = Path(args.out)
    if args.replay is not None:
        rows = run_encounter(spec, cfg, args.replay, out)
        print(json.dumps(rows, indent=2, default=str))
        return 0
    if args.replay_search is not None:
        return _replay_search(spec, cfg, Path(args.replay_search), out)
    if args.search:
        return _search(args, spec, cfg, out)
    from tqdm import tqdm  # type: ignore[import-untyped]

    # A bar only on a terminal; in a log file a plain line every 5 % of the encounters.
    tty = sys.stderr.isatty()
    bar = tqdm(total=spec.encounters, unit="enc", file=sys.stderr, disable=args.quiet or not tty)
    step = max(1, spec.encounters // 20)

    def progress(done: int, total: int) -> None:
        bar.update(1)
        if not tty and not args.quiet and (done % step == 0 or done == total):
            print(f"campaign: {done}/{total} encounters", file=sys.stderr, flush=True)

    t0 = time.monotonic()
    code = revision()
    rows = run_campaign(spec, cfg, args.workers, args.backend, args.address, progress)
    bar.close()
    doc = write_outputs(out, spec, rows, time.monotonic() - t0, _command(), code)
    for method, figures in doc["aggregate"]["methods"].items():
        print(
            f"{method:>11}: {figures['encounters']} in envelope, "
            f"{figures['violations']} with a violation, goal rate {figures['goal_rate']:.3f}, "
            f"min sep/r_min {figures['min_sep_ratio_min']:.2f}"
        )
    from .campaign_report import campaign_verdict

    verdict = campaign_verdict(doc)
    print("\n".join(verdict.text()))
    print(f"summary: {(out / 'index.html').resolve()}")
    return {True: 0, False: 1, None: 2}[verdict.safe]


def _search(args: argparse.Namespace, spec: CampaignSpec, cfg: CompanionConfig, out: Path) -> int:
    """`campaign --search`: the worst encounter found for each method, within a budget."""
    from companion.logs.flightlog import json_safe

    from .page import number
    from .search import search, summary

    out.mkdir(parents=True, exist_ok=True)
    methods = args.method or list(spec.methods)
    prov = _provenance()  # the code as the search starts
    for method in methods:
        res = search(spec, cfg, method, args.budget, args.seed, args.workers)
        doc = {"provenance": prov, **summary(res, args.spec, out)}
        (out / f"search-{method}.json").write_text(json.dumps(json_safe(doc), indent=2) + "\n")
        w = doc["worst"]
        print(
            f"{method:>11}: worst min sep/r_min {number(w['min_sep_ratio'])} "
            f"({w['class']}, {'inside' if w['in_envelope'] else 'OUTSIDE'} the envelope), "
            f"found at flight {w['found_at_flight']} of {doc['flights']}, "
            f"{doc['elapsed_s']:.0f} s; replay: {doc['replay']}",
            flush=True,
        )
    return 0


def _replay_search(spec: CampaignSpec, cfg: CompanionConfig, found: Path, out: Path) -> int:
    """Fly the worst encounter a search found again, with logs."""
    from .campaign import run_method
    from .search import encounter_at

    try:
        doc = json.loads(found.read_text())
        method, x = str(doc["method"]), [float(v) for v in doc["worst"]["x"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"{found}: not a search result ({exc})") from exc
    row = run_method(encounter_at(spec, x), cfg, method, out / method)
    print(json.dumps(row, indent=2, default=str))
    return 0


def _cmd_fuzz(args: argparse.Namespace) -> int:
    from companion.config import load_config

    from .fuzz import run_fuzz

    cfg = load_config(Path(args.config))
    if args.udp:
        from .fuzz import run_udp_fuzz

        if not args.out:
            raise ConfigError("fuzz --udp needs --out (flight logs and truth go there)")
        u = run_udp_fuzz(
            cfg, Path(args.scenario), Path(args.out), args.cases, args.rate_hz, args.seed
        )
        if args.json:
            print(json.dumps(u, indent=2))
            return 0
        print(
            f"{u['cases']} hostile cases ({u['datagrams']} datagrams) at {u['rate_hz']:.0f} Hz "
            f"over {u['attack_s']:.0f} s, signing {'on' if u['signing'] else 'off'}: vehicle in "
            f"OFFBOARD {u['offboard_share_during_attack']:.1%} of the attack, "
            f"{u['offboard_losses']} offboard losses; setpoints sent {u['setpoints_sent']}, "
            f"received by the vehicle {u['setpoints_received_by_vehicle']}; violations "
            f"{u['violations']}, min true separation {u['min_true_separation_m']:.1f} m "
            f"(r_min {u['r_min_m']:.0f} m), goal reached {u['reached_goal']}"
        )
        for reason, n in sorted(u["rejected_mavlink"].items(), key=lambda kv: -kv[1]):
            print(f"  refused {n:>7}  {reason}")
        return 0
    res = run_fuzz(cfg, args.cases, args.seed).as_dict()
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(
            f"{res['cases']} cases in {res['elapsed_s']:.0f} s: {res['crashes']} crashes, "
            f"{res['bad_setpoints']} bad setpoints of {res['setpoints_checked']} checked"
        )
        for source, reasons in res["rejected"].items():
            for reason, n in sorted(reasons.items(), key=lambda kv: -kv[1]):
                print(f"  {source}: {reason}: {n}")
        if res["first_crash"]:
            print(f"first crash: {res['first_crash']}")
    return 1 if res["crashes"] or res["bad_setpoints"] else 0


def _cmd_bench_mqtt(args: argparse.Namespace) -> int:
    from .bench import format_table
    from .bench_mqtt import bench_mqtt

    res = bench_mqtt(
        publishers=args.publishers,
        rate_hz=args.rate,
        companions=args.companions,
        duration_s=args.duration,
        precision=args.precision,
    )
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(json.dumps(res["setup"]))
        cols = [c for c in res["rows"][0] if c != "rejected"]
        print(format_table(res["rows"], cols))
    return 0


def _cmd_bench_soak(args: argparse.Namespace) -> int:
    from companion.config import load_config

    from .bench import bench_soak, format_table

    rows = bench_soak(load_config(Path(args.config)), args.hours, args.neighbors)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(format_table(rows, list(rows[0])))
    return 0


def _cmd_bench_structured(args: argparse.Namespace) -> int:
    from .bench import bench_structured, format_table, summarise_structured

    rows = bench_structured(duration_s=args.duration, base=_estimator_config(args))
    if args.json:
        print(
            json.dumps({"provenance": _provenance(), "bench": "structured", "rows": rows}, indent=2)
        )
        return 0
    keys = ["motion", "horizon_s", "estimator", "cases", "pred_err_m", "vs_model_based", "coverage"]
    print(format_table(summarise_structured(rows), keys))
    return 0


def _cmd_bench_codec(args: argparse.Namespace) -> int:
    from .bench import bench_codec, format_table

    rows = bench_codec(args.repeats)
    if args.json:
        print(json.dumps({"provenance": _provenance(), "rows": rows}, indent=2))
    else:
        print(format_table(rows, ["message", "bytes", "pymavlink_us", "fastcodec_us", "speedup"]))
    return 0


def _cmd_bench_loop(args: argparse.Namespace) -> int:
    from companion.config import EstimatorConfig

    from .bench import bench_loop, bench_startup, format_table

    estimator = _estimator_config(args)
    rows = bench_loop(duration_s=args.duration, estimator=estimator)
    startup = bench_startup()
    if args.json:
        kind = (estimator or EstimatorConfig()).kind
        doc = {"provenance": _provenance(), "estimator": kind, "rows": rows, "startup": startup}
        print(json.dumps(doc, indent=2))
    else:
        print(
            format_table(
                rows,
                [
                    "case",
                    "tick_hz",
                    "ticks",
                    "msgs_per_s",
                    "tick_compute_p50_us",
                    "tick_compute_p99_us",
                    "jitter_p50_ms",
                    "jitter_p99_ms",
                    "overruns",
                    "tracks",
                    "first_setpoint_s",
                ],
            )
        )
        imported = startup["plotting_imported"] or "none"
        print(
            f"start-up: `companion run` imports in {startup['run_import_s']:.2f} s "
            f"(fresh interpreter); plotting/analysis packages imported: {imported}"
        )
    return 0


# The exit status of a verdict: 0 safe, 1 not safe, 2 cannot be judged (no r_min, damaged).
_EXIT = {True: 0, False: 1, None: 2}


def _cmd_analyze(args: argparse.Namespace) -> int:
    from sim_bridge.truth import read_truth

    from .flightdata import read
    from .report import analyse

    fd = read(Path(args.log))
    if args.r_min is not None:
        if fd.r_min_m is not None and fd.r_min_m != args.r_min:
            fd.notes.append(f"r_min {args.r_min:g} m from --r-min, not the log's {fd.r_min_m:g} m")
        fd.r_min_m = args.r_min
    truth = read_truth(Path(args.truth)) if args.truth else None
    ids = dict(pair.split("=", 1) for pair in args.match or [])
    if truth is not None and args.scenario:
        from sim_bridge.scenario import load_scenario

        sc = load_scenario(Path(args.scenario))
        for s in sc.intruders:
            ids.update(dict.fromkeys(s.track_ids, s.id))
    metrics = analyse(fd, Path(args.out), truth, ids)
    print(f"{fd.kind} log, {metrics.get('records')} records")
    print("\n".join(_verdict_lines(metrics)))
    print(f"report: {(Path(args.out) / 'report.html').resolve()}")
    return _EXIT[metrics["verdict"]["safe"]]


def _verdict_lines(metrics: dict[str, Any]) -> list[str]:
    """The report's verdict block as terminal lines (what `report.html` opens with)."""
    from .page import Verdict

    return Verdict(**metrics["verdict"]).text()


def _cmd_replay(args: argparse.Namespace) -> int:
    from companion.config import read_toml

    from .replay import replay

    overrides = read_toml(Path(args.config)) if args.config else None
    metrics = replay(Path(args.log), Path(args.out), overrides)
    print(f"replayed {metrics['replay']['ticks']} ticks")
    print("\n".join(_verdict_lines(metrics)))
    print(f"report: {(Path(args.out) / 'report.html').resolve()}")
    return 0


def _cmd_results(args: argparse.Namespace) -> int:
    from .results import render

    page = render([Path(p) for p in args.inputs])
    Path(args.out).write_text(page)
    print(f"results: {Path(args.out).resolve()} from {len(args.inputs)} input(s)")
    return 0


def _examples(*commands: str) -> str:
    """A subcommand's help epilog: commands to paste, run from the checkout's root."""
    return "examples:\n" + "\n".join(f"  {c}" for c in commands)


def register(sub: Subparsers) -> None:
    """Add the evidence and analysis subcommands to the `companion` command (its entry point
    `companion.commands`; the flight product never imports this package)."""

    demo = sub.add_parser(
        "demo",
        help="run the paper scenario offline and write its report",
        epilog=_examples("companion demo --out out/demo"),
    )
    demo.add_argument("--out", default="out/demo", help="report folder")
    demo.add_argument("--config", help="companion TOML (default configs/paper.toml)")
    demo.add_argument("--scenario", help="scenario TOML (default configs/scenarios/paper.toml)")
    demo.set_defaults(func=_cmd_demo)

    sitl = sub.add_parser(
        "sitl",
        help="fly a scenario against sim_bridge and summarise it",
        epilog=_examples(
            "companion sitl --lockstep --scenario configs/scenarios/crossing.toml "
            "--config configs/companion.toml --out out/crossing",
            "companion sitl --scenario configs/scenarios/head_on.toml --autopilot ardupilot "
            "--via-mavproxy --config configs/companion.toml --out out/head_on",
        )
        + "\n\nexit status: 0 when the simulator's truth stayed ≥ r_min, 1 when it did not",
    )
    sitl.add_argument("--scenario", required=True, help="scenario TOML (configs/scenarios/)")
    sitl.add_argument("--config", help="companion TOML (default: built-in defaults)")
    sitl.add_argument("--out", required=True, help="folder for summary.json and the logs")
    sitl.add_argument("--lockstep", action="store_true", help="faster than real time, one process")
    sitl.add_argument("--backend", choices=["pymavlink", "mavsdk"], help="override link.backend")
    sitl.add_argument("--autopilot", choices=["px4", "ardupilot"], help="override [sim] autopilot")
    sitl.add_argument(
        "--via-mavproxy", action="store_true", help="real time: MAVProxy routes between them"
    )
    sitl.set_defaults(func=_cmd_sitl)

    an = sub.add_parser(
        "analyze",
        help="report for a companion log, a .tlog or a PX4 .ulg",
        epilog=_examples(
            "companion analyze out/crossing/companion.mcap --truth out/crossing/truth.csv "
            "--scenario configs/scenarios/crossing.toml --out out/crossing/report",
            "companion analyze flight.ulg --r-min 10 --out out/flight-report",
        )
        + "\n\nexit status: 0 SAFE, 1 NOT SAFE, 2 unreadable or cannot be judged (no r_min,\n"
        "or a damaged log that was safe on what could be read)",
    )
    an.add_argument("log", help="companion MCAP (or its folder), MAVLink .tlog or PX4 .ulg")
    an.add_argument(
        "--r-min", type=float, metavar="M", help="protected radius for logs that carry none, m"
    )
    an.add_argument("--out", required=True, help="report folder (report.html, metrics.json)")
    an.add_argument("--truth", help="sim_bridge ground-truth CSV")
    an.add_argument("--scenario", help="scenario TOML, to match tracks to truth ids")
    an.add_argument("--match", action="append", help="TRACK=TRUTH_ID pairs, e.g. icao:C0FFEE=HEAD")
    an.set_defaults(func=_cmd_analyze)

    rp = sub.add_parser(
        "replay",
        help="recorded inputs through the filter with other parameters",
        epilog=_examples(
            "companion replay out/crossing/companion.mcap --config configs/paper.toml "
            "--out out/crossing/replay"
        ),
    )
    rp.add_argument("log", help="companion MCAP log (its .tlog beside it)")
    rp.add_argument("--config", help="TOML with the parameters to change (others as recorded)")
    rp.add_argument("--out", required=True, help="report folder of the replay")
    rp.set_defaults(func=_cmd_replay)

    cp = sub.add_parser(
        "campaign",
        help="Monte Carlo encounters: ours vs baselines, faults",
        epilog=_examples(
            "companion campaign --spec configs/campaigns/background.toml --out out/background -q",
            "companion campaign --spec configs/campaigns/background.toml --out out/bg17 "
            "--replay 17",
            "companion campaign --spec configs/campaigns/small.toml --out out/search --search "
            "--budget 60 --method ours",
        )
        + "\n\nexit status of a campaign: 0 SAFE, 1 NOT SAFE (the first method lost\n"
        "separation inside the envelope), 2 nothing inside the envelope to judge",
    )
    cp.add_argument("--spec", required=True, help="campaign TOML (configs/campaigns/)")
    cp.add_argument("--out", required=True, help="folder for campaign.json, encounters.csv")
    cp.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="processes (default: cores)"
    )
    cp.add_argument("--backend", choices=["local", "ray"], default="local", help="where to fly")
    cp.add_argument("--address", default="local", help="Ray cluster address ('local': start one)")
    cp.add_argument("--encounters", type=int, help="override the spec's number of encounters")
    cp.add_argument("--replay", type=int, metavar="INDEX", help="fly one encounter, with logs")
    cp.add_argument(
        "--search", action="store_true", help="falsification: CMA-ES for the worst encounter"
    )
    cp.add_argument("--budget", type=int, default=120, help="with --search: flights per method")
    cp.add_argument("--method", action="append", help="with --search: method(s) (default: all)")
    cp.add_argument("--seed", type=int, default=1, help="with --search: the optimiser's seed")
    cp.add_argument("--replay-search", metavar="FILE", help="fly a search's worst, with logs")
    cp.set_defaults(func=_cmd_campaign)

    res = sub.add_parser(
        "results",
        help="docs/results.md from campaign.json and bench --json output",
        epilog=_examples("companion results docs/results/*.json --out docs/results.md"),
    )
    res.add_argument("inputs", nargs="+", help="campaign.json, `bench tick|lockstep --json`")
    res.add_argument("--out", required=True, help="the Markdown page to write")
    res.set_defaults(func=_cmd_results)

    fz = sub.add_parser(
        "fuzz",
        help="hostile MAVLink input against the decoder and the tick",
        epilog=_examples(
            "companion fuzz --cases 2000 --json",
            "companion fuzz --udp --rate-hz 500 --out out/fuzz-udp",
        ),
    )
    fz.add_argument("--cases", type=int, default=20_000, help="hostile inputs to try")
    fz.add_argument("--seed", type=int, default=0, help="the generator's seed")
    fz.add_argument("--config", default=_FLIGHT_CONFIG, help="companion TOML")
    fz.add_argument("--json", action="store_true", help="machine-readable output")
    fz.add_argument(
        "--udp",
        action="store_true",
        help="attack a running daemon over UDP from a second address while sim-bridge flies it",
    )
    fz.add_argument(
        "--scenario",
        default=str(CONFIGS / "scenarios" / "head_on.toml"),
        help="with --udp: the flight under attack",
    )
    fz.add_argument("--rate-hz", type=float, default=1000.0, help="with --udp: cases per second")
    fz.add_argument("--out", help="with --udp: where the flight's logs go")
    fz.set_defaults(func=_cmd_fuzz)

    bench = sub.add_parser(
        "bench",
        help="benchmarks that print figures",
        epilog=_examples("companion bench tick", "companion bench lockstep --json --top 0"),
    )
    bench_sub = bench.add_subparsers(dest="bench", required=True, help="which benchmark")
    tick = bench_sub.add_parser(
        "tick",
        help="row assembly + QP cost per tick vs bare solve",
        epilog=_examples("companion bench tick --backend daqp --json"),
    )
    tick.add_argument("--json", action="store_true", help="machine-readable output")
    tick.add_argument("--ticks", type=int, default=2000, help="ticks per case")
    tick.add_argument(
        "--backend", action="append", choices=["piqp", "daqp"], help="QP solver (default: both)"
    )
    tick.add_argument("--config", default=_FLIGHT_CONFIG, help="companion TOML: its filter")
    tick.set_defaults(func=_cmd_bench_tick)
    ls = bench_sub.add_parser(
        "lockstep",
        help="lockstep sim-seconds per wall-second + profile",
        epilog=_examples("companion bench lockstep --duration 30 --top 8"),
    )
    ls.add_argument("--json", action="store_true", help="machine-readable output")
    ls.add_argument("--top", type=int, default=12, help="profile entries per scenario (0: none)")
    ls.add_argument("--duration", type=float, default=60.0, help="simulated seconds per flight")
    ls.add_argument("--config", default=_FLIGHT_CONFIG, help="companion TOML")
    ls.set_defaults(func=_cmd_bench_lockstep)
    est = bench_sub.add_parser(
        "estimation",
        help="the bank's estimators and filterpy's IMM on seeded cases",
        epilog=_examples("companion bench estimation --estimators imm,kalman --duration 60"),
    )
    est.add_argument("--json", action="store_true", help="machine-readable rows, one per case")
    est.add_argument("--duration", type=float, default=120.0, help="simulated seconds per case")
    est.add_argument(
        "--bias-m", type=float, default=0.0, help="GNSS-like bias σ per axis in noisy cases"
    )
    est.add_argument(
        "--bias-share",
        type=float,
        default=None,
        help="the bank's estimator.bias_share (default: that of --config, else 0)",
    )
    _bank_config(est)
    est.add_argument(
        "--estimators",
        type=lambda s: s.split(","),
        default=None,
        help="comma-separated bank kinds and filterpy_imm (default: all)",
    )
    est.set_defaults(func=_cmd_bench_estimation)
    st = bench_sub.add_parser(
        "structured",
        help="repeating motion (orbit, figure-eight, survey) 1-3 s ahead: the learned kinds",
        epilog=_examples("companion bench structured --duration 120"),
    )
    st.add_argument("--json", action="store_true", help="machine-readable rows, one per case")
    st.add_argument("--duration", type=float, default=300.0, help="simulated seconds per case")
    _bank_config(st)
    st.set_defaults(func=_cmd_bench_structured)
    lp = bench_sub.add_parser(
        "loop",
        help="daemon tick compute and jitter under a MAVLink flood",
        epilog=_examples("companion bench loop --duration 10 --config configs/companion.toml"),
    )
    lp.add_argument("--json", action="store_true", help="machine-readable output")
    lp.add_argument("--duration", type=float, default=20.0, help="seconds of daemon run")
    lp.add_argument(
        "--config",
        default=None,
        help="the daemon's [estimator] settings from this configuration (default: built-in)",
    )
    lp.set_defaults(func=_cmd_bench_loop)
    cd = bench_sub.add_parser(
        "codec",
        help="decoding a datagram: pymavlink beside our hot-path decoder",
        epilog=_examples("companion bench codec --json"),
    )
    cd.add_argument("--json", action="store_true", help="machine-readable output")
    cd.add_argument("--repeats", type=int, default=20_000, help="decodes per message and decoder")
    cd.set_defaults(func=_cmd_bench_codec)
    sk = bench_sub.add_parser(
        "soak",
        help="hours of lockstep flight, traffic coming and going",
        epilog=_examples("companion bench soak --hours 0.5 --neighbors 20"),
    )
    sk.add_argument("--json", action="store_true", help="machine-readable output")
    sk.add_argument("--hours", type=float, default=2.0, help="simulated hours")
    sk.add_argument("--neighbors", type=int, default=50, help="intruders, each passing once")
    sk.add_argument("--config", default=_FLIGHT_CONFIG, help="companion TOML")
    sk.set_defaults(func=_cmd_bench_soak)
    ba = bench_sub.add_parser(
        "analyze",
        help="analysis time and memory on a long synthetic log",
        epilog=_examples("companion bench analyze --minutes 10 --json"),
    )
    ba.add_argument("--json", action="store_true", help="machine-readable output")
    ba.add_argument("--minutes", type=float, default=60.0, help="length of the synthetic log")
    ba.add_argument("--neighbors", type=int, default=20, help="tracks in it")
    ba.set_defaults(func=_cmd_bench_analyze)
    bm = bench_sub.add_parser(
        "mqtt",
        help="fleet feed through mosquitto: 500 publishers at 2 Hz",
        epilog=_examples("companion bench mqtt --publishers 100 --duration 10"),
    )
    bm.add_argument("--json", action="store_true", help="machine-readable output")
    bm.add_argument("--publishers", type=int, default=500, help="simulated fleet members")
    bm.add_argument("--rate", type=float, default=2.0, help="reports per second per publisher")
    bm.add_argument("--companions", type=int, default=10, help="receivers on spatial topics")
    bm.add_argument("--duration", type=float, default=20.0, help="measured seconds")
    bm.add_argument("--precision", type=int, default=6, help="geohash precision of the cells")
    bm.set_defaults(func=_cmd_bench_mqtt)
