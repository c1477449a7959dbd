"""The ``elsync`` command: one small function per verb, calling library code.

Exit codes: 0 ok, 2 bad usage or configuration (one line on stderr), 1 runtime fault.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_FAULT, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad usage discovered after parsing (exit 2)."""


def _duration(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return v


def _live_address(text: str) -> tuple[str, int]:
    from .live import LiveUsageError, parse_address

    try:
        return parse_address(text)
    except LiveUsageError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _start_live(args, name: str, scen, agents):
    """The live aggregator for ``--live`` (None without it); UsageError (exit 2) if it cannot serve there.
    It offers the scenario's ``live.tunable`` keys as parameters to ``agents`` (read-only without them)."""
    if args.live is None:
        return None
    from .live import LiveUsageError, check_bind, require_sdk
    from .live.server import AggregatorError, start_aggregator

    host, port = args.live
    try:
        require_sdk()
        warning = check_bind(host, args.live_public)
    except LiveUsageError as exc:
        raise UsageError(f"--live: {exc}") from None
    if warning:
        print(f"elsync {args.verb}: {warning}", file=sys.stderr)
    try:
        srv = start_aggregator(host, port, name=name, tunable=scen.tunable, agents=agents)
    except AggregatorError as exc:
        raise UsageError(f"--live {host}:{port}: cannot start the live server: {exc}") from None
    print(f"live view: {srv.url} (Foxglove: Open connection > Foxglove WebSocket; layout: docs/foxglove/)",
          file=sys.stderr, flush=True)
    if scen.tunable:
        print("live tuning (Foxglove's Parameters panel): " + ", ".join(f"{t.key} in [{t.lo:g}, {t.hi:g}]"
                                                                         for t in scen.tunable),
              file=sys.stderr, flush=True)
    return srv


def _load(path: str, *, sync: bool | None = None, duration: float | None = None):
    from .config import load

    return load(path).with_overrides(sync=sync, duration=duration)


def _load_run(args):
    """The scenario of ``args.config`` with the overrides of :func:`_run_options` applied."""
    return _load(args.config, sync=False if args.no_sync else None, duration=args.duration)


def cmd_sim(args) -> int:
    from . import metrics
    from .sim import simlog
    from .sim.engine import DIVERGENCE_BOUND, simulate

    scen = _load_run(args)
    if args.out and args.no_log:
        raise UsageError("--out and --no-log contradict each other")
    out = None if args.no_log else Path(args.out or f"runs/{scen.name}{'-nosync' if not scen.sync else ''}.mcap")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    _say_if_cold_sim(scen)
    result = simulate(scen, record_all=out is not None)  # without a log, only what the metrics need
    print(metrics.table(metrics.of_result(result), f"{scen.name}: {len(scen.agents)} agents, "
                                                   f"{scen.duration:g} s, sync {'on' if scen.sync else 'off'}"))
    if result.diverged_at is not None:
        print(f"diverged at t = {result.diverged_at:g} s (|e| past {DIVERGENCE_BOUND:g} or not finite): "
              f"the run stopped there")
    print(f"simulated {scen.duration:g} s in {result.wall_time:.2f} s "
          f"({scen.duration / max(result.wall_time, 1e-9):.0f}x real time)")
    if out is not None:
        t0 = time.perf_counter()
        n = simlog.write(result, out)
        took = time.perf_counter() - t0
        print(f"log: {out} ({n} messages in {took:.2f} s; with the log, "
              f"{scen.duration / max(result.wall_time + took, 1e-9):.0f}x real time)")
    return EXIT_OK


def _say_if_cold_sim(scen) -> None:
    """A line before a first run's compile of the simulator's loop (numba's cache holds none for these
    sources): it takes a minute or more, once."""
    from .sim import engine

    if engine.loop_is_cached(scen):
        return
    if scen.spec.law_id < 0:
        print(f"compiling the simulator's loop for the plug-in law {scen.law} (after each edit of its file only, "
              "about 20 s on 2 cores; later runs load it from numba's cache)...", file=sys.stderr, flush=True)
    else:
        print(f"compiling the simulator's loop for the law {scen.law} on the {scen.model} model (first run only, "
              "about a minute on 2 cores; later runs load it from numba's cache)...", file=sys.stderr, flush=True)


def _precompile(scen) -> None:
    """The agents' kernels compiled (or loaded) before the agents start, with progress lines on a cold cache."""
    from .runtime.precompile import compile_if_cold

    if all(a.device.type == "sim" for a in scen.agents):  # else launch refuses (LaunchError)
        compile_if_cold(scen, progress="auto")


def cmd_sweep(args) -> int:
    from .analysis.gaincheck import condition_columns
    from .sim.sweep import SweepError, sweep

    if args.resume and (args.config or args.set or args.error_bound is not None):
        raise UsageError("--resume DIR takes no CONFIG, --set or --error-bound (they are in DIR/sweep.json)")
    if not args.resume and not args.config:
        raise UsageError("give CONFIG (or --resume DIR)")
    if args.workers is not None and args.scheduler:
        raise UsageError("--workers and --scheduler contradict each other")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: expected 1 or more")
    try:
        summary = sweep(args.config, args.set or [], seeds=args.seeds, duration=args.duration, out_dir=args.out,
                        resume=args.resume, workers=args.workers, scheduler=args.scheduler, chunk=args.chunk,
                        error_bound=args.error_bound, conditions=condition_columns)
    except SweepError as exc:
        raise UsageError(str(exc)) from None
    from .analysis.sweepplot import plot_summary

    figures = plot_summary(summary)
    print(f"{summary.variants} variants ({summary.run} run now) in {summary.wall_s:.1f} s, "
          f"{summary.rate / 1e6:.2f} M agent-ticks/s; results: {summary.results}")
    for fig in figures:
        print(f"figure: {fig}")
    return EXIT_OK


def cmd_tune(args) -> int:
    from .tune.study import TuneError, _unit, save_json, summary_lines, tune

    if args.workers is not None and args.scheduler:
        raise UsageError("--workers and --scheduler contradict each other")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: expected 1 or more")
    try:
        res = tune(args.config, args.set or [], trials=args.trials, seeds=args.seeds, duration=args.duration,
                   objective=args.objective, sampler=args.sampler, seed=args.seed, timeout=args.timeout,
                   out_dir=args.out, resume=args.resume, workers=args.workers, scheduler=args.scheduler,
                   model=args.model, start=args.start, holdout=args.holdout)
    except TuneError as exc:
        raise UsageError(str(exc)) from None
    from .config import load

    unit = _unit(load(args.config)) if args.objective != "peak_tau" else "N m"
    for line in summary_lines(res, args.objective, unit):
        print(line)
    save_json(res, res.out / "tune.json")
    return EXIT_OK if res.best is not None else EXIT_FAULT


def cmd_check_gains(args) -> int:
    from .analysis.gaincheck import report

    text, _ = report(_load(args.config))
    print(text)
    return EXIT_OK


def cmd_agent(args) -> int:
    from .runtime.agent import AgentFault, run_agent

    scen = _load_run(args)
    try:
        scen.agent_index(args.id)
    except KeyError:
        raise UsageError(f"--id {args.id}: no such agent in {args.config} "
                         f"(ids: {', '.join(str(a.id) for a in scen.agents)})") from None
    out = Path(args.out or f"runs/{scen.name}-agent{args.id}.mcap")
    out.parent.mkdir(parents=True, exist_ok=True)
    import devices

    from .net.auth import AuthSetupError

    if not 0.0 <= args.phase_us < scen.dt * 1e6:
        raise UsageError(f"--phase-us {args.phase_us}: expected 0 <= phase < the tick period "
                         f"({scen.dt * 1e6:g} us)")
    if args.live is not None and args.live_forward:
        raise UsageError("--live and --live-forward contradict each other")
    live = _start_live(args, f"elsync agent {args.id} ({scen.name})", scen, [args.id])
    from .runtime.precompile import cold

    if cold(scen.spec):
        print(f"elsync agent {args.id}: compiling the 1 kHz tick for this machine before the device starts "
              "(first run only, up to a minute on 2 cores; later runs load it from numba's cache)...",
              file=sys.stderr, flush=True)
    try:
        return run_agent(scen, args.id, str(out), realtime=not args.no_realtime, cpu=args.cpu,
                         phase_ns=int(args.phase_us * 1000),
                         live=live.listen if live is not None else args.live_forward)
    except AuthSetupError as exc:
        raise UsageError(f"{args.config}: {exc}") from None
    except devices.DeviceError as exc:
        from devices.base import DEV_NOT_CALIBRATED

        if exc.code == DEV_NOT_CALIBRATED:  # the user has something to do: not a fault of the run
            print(f"elsync agent {args.id}: {exc.message} (elsync device check shows the calibration)",
                  file=sys.stderr)
            return EXIT_USAGE
        print(f"elsync agent {args.id}: device: {exc}", file=sys.stderr)
        return EXIT_FAULT
    except (AgentFault, OSError) as exc:
        print(f"elsync agent {args.id}: {exc}", file=sys.stderr)
        return EXIT_FAULT
    finally:
        if live is not None:
            live.stop()


def _launch_and_report(config_path: str, scen, out_dir: Path, title: str, realtime: bool = True,
                       live=None) -> int:
    from .analysis import livesummary
    from .runtime.launch import LaunchError, launch

    try:
        paths, codes = launch(config_path, scen, out_dir, realtime=realtime,
                              live_forward=live.listen if live is not None else None)
    except LaunchError as exc:
        raise UsageError(str(exc)) from None
    finally:
        if live is not None:
            live.stop()
    present = [p for p in paths if p.exists()]
    if present:
        print(livesummary.summary([str(p) for p in present], title=title))
    bad = {a.id: c for a, c in zip(scen.agents, codes) if c != 0}
    if bad:
        print(f"agents that did not end cleanly (exit codes): {bad}", file=sys.stderr)
    return EXIT_FAULT if bad or len(present) < len(paths) else EXIT_OK


def cmd_launch(args) -> int:
    scen = _load_run(args)
    out_dir = Path(args.out or f"runs/{scen.name}-live")
    live = _start_live(args, f"elsync launch ({scen.name})", scen, [a.id for a in scen.agents])
    _precompile(scen)
    return _launch_and_report(args.config, scen, out_dir, f"{scen.name}: {len(scen.agents)} agent processes on "
                              f"loopback, {scen.duration:g} s, sync {'on' if scen.sync else 'off'}",
                              realtime=not args.no_realtime, live=live)


def cmd_demo(args) -> int:
    from .paths import default_config

    path = str(default_config("ch3_exp.yaml"))
    scen = _load(path, duration=args.duration)
    out_dir = Path(args.out)
    print(f"demo: {scen.name} (thesis 3.7), {len(scen.agents)} agents with simulated Touch devices, "
          f"{scen.duration:g} s, one process each on 127.0.0.1 ...", flush=True)
    live = _start_live(args, f"elsync demo ({scen.name})", scen, [a.id for a in scen.agents])
    _precompile(scen)
    code = _launch_and_report(path, scen, out_dir, f"{scen.name}: live run", live=live)
    logs = sorted(out_dir.glob(f"{scen.name}-agent*.mcap"))
    print(f"\nlogs: {', '.join(str(p) for p in logs)}")
    print(f"summary again:  elsync replay {out_dir}/{scen.name}-agent*.mcap")
    print(f"figures:        elsync plot {out_dir}/{scen.name}-agent*.mcap --out {out_dir}/figures")
    print("open in Foxglove: any of the .mcap files (JSON messages with jsonschema)")
    return code


def cmd_replay(args) -> int:
    from .analysis import replay

    missing = [p for p in args.logs if not Path(p).is_file()]
    if missing:
        raise UsageError(f"no such log file: {', '.join(missing)}")
    if args.recover:
        if len(args.logs) != 1:
            raise UsageError("--recover takes exactly one LOG")
        print(f"{args.logs[0]} -> {args.recover}: {replay.recover_copy(args.logs[0], args.recover)}")
    try:
        print(replay.describe(args.logs))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.csv:
        files = replay.export_csv(args.logs, Path(args.csv))
        print(f"csv: {len(files)} files in {args.csv}")
    if args.rerun:
        from .analysis.rerun import report, rerun_file

        ok_all = True
        for p in args.logs:
            text, ok = report(rerun_file(p))
            print(f"re-run of {p}:\n{text}")
            ok_all &= ok
        return EXIT_OK if ok_all else EXIT_FAULT
    return EXIT_OK


def cmd_view(args) -> int:
    from .live import LiveUsageError, check_bind, require_sdk

    missing = [p for p in args.logs if not Path(p).is_file()]
    if missing:
        raise UsageError(f"no such log file: {', '.join(missing)}")
    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: expected 0..65535")
    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise UsageError(f"--speed {args.speed}: expected a positive factor")
    try:
        require_sdk()
        warning = check_bind(args.host, args.live_public)
    except LiveUsageError as exc:
        raise UsageError(str(exc)) from None
    if warning:
        print(f"elsync view: {warning}", file=sys.stderr)
    from .live.view import serve
    from .log.reader import LogReadError

    def ready(port, tl):
        print(f"serving {len(tl)} messages of {len(tl.topics)} topics from {len(args.logs)} logs "
              f"({(tl.end_ns - tl.start_ns) * 1e-9:.1f} s) on ws://{args.host}:{port}; "
              f"Ctrl-C to stop", flush=True)

    try:
        n = serve(args.logs, args.host, args.port, speed=args.speed, on_ready=ready)
    except (ValueError, LogReadError) as exc:
        raise UsageError(str(exc)) from None
    except RuntimeError as exc:  # the SDK's bind failure (port in use, address not local)
        raise UsageError(f"cannot serve on {args.host}:{args.port}: {' '.join(str(exc).split())}") from None
    print(f"played {n} messages")
    return EXIT_OK


def cmd_plot(args) -> int:
    from .analysis.plot import PlotUnavailable, plot_logs

    try:
        paths = plot_logs(args.logs, args.out, labels=args.label)
    except PlotUnavailable as exc:
        print(f"elsync plot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    for p in paths:
        print(p)
    return EXIT_OK


def cmd_reproduce(args) -> int:
    from .analysis.plot import PlotUnavailable
    from .analysis.reproduce import reproduce

    try:
        md = reproduce(args.out, duration=args.duration, logs=args.logs, progress=print)
    except PlotUnavailable as exc:
        print(f"elsync reproduce: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"results: {md}")
    return EXIT_OK


def cmd_device_check(args) -> int:
    from .runtime import devicecheck

    try:
        if args.config is not None:
            if args.id is None:
                raise UsageError("--config needs --id (the agent whose device: section to check)")
            target = devicecheck.target_from_config(args.config, args.id, name=args.name)
        else:
            if args.id is not None:
                raise UsageError("--id needs --config")
            name = "Default Device" if args.name is None else devicecheck.device_name_arg(args.name)
            target = devicecheck.Target(args.library or "libHD.so", name)
        return devicecheck.run(target, seconds=args.seconds, readout=args.readout, torque_test=args.torque_test,
                               report=args.report)
    except devicecheck.CheckUsageError as exc:
        raise UsageError(str(exc)) from None
    except (UsageError, KeyboardInterrupt):
        raise
    except Exception as exc:  # noqa: BLE001 - never a traceback: one line, exit 1
        from .config import ConfigError

        if isinstance(exc, ConfigError):
            raise
        print(f"elsync device check: unexpected error: {type(exc).__name__}: {' '.join(str(exc).split())}",
              file=sys.stderr)
        return EXIT_FAULT


def cmd_excite(args) -> int:
    """``elsync excite``: run one agent's device alone along a designed excitation and log it."""
    from .ident.excite import run_from_config

    scen = _load(args.config)
    try:
        scen.agent_index(args.id)
    except KeyError:
        raise UsageError(f"--id {args.id}: no such agent in {args.config} "
                         f"(ids: {', '.join(str(a.id) for a in scen.agents)})") from None
    if args.periods < 1:
        raise UsageError(f"--periods {args.periods}: expected at least 1")
    import devices

    try:
        code, _, _ = run_from_config(args.config, args.id, duration=args.duration, periods=args.periods,
                                     out=args.out, harmonics=args.harmonics,
                                     say=lambda text: print(text, flush=True))
    except ValueError as exc:   # no trajectory fits the limits
        raise UsageError(str(exc)) from None
    except devices.DeviceError as exc:
        print(f"elsync excite: device: {exc}", file=sys.stderr)
        return EXIT_FAULT
    return code


def cmd_identify(args) -> int:
    """``elsync identify``: estimate the model's parameters from excitation logs."""
    from .ident import logs as ident_logs
    from . import modelfile
    from .ident.estimate import PoorExcitation

    missing = [p for p in args.logs if not Path(p).is_file()]
    if missing:
        raise UsageError(f"no such log file: {', '.join(missing)}")
    if not 0.0 <= args.holdout < 1.0:
        raise UsageError(f"--holdout {args.holdout}: expected a fraction in [0, 1)")
    t0 = time.perf_counter()
    try:
        ld, fit = ident_logs.run(args.logs, model=args.model, agent_id=args.id, holdout=args.holdout,
                                 max_cond=args.max_cond)
    except (ident_logs.InputError, PoorExcitation) as exc:
        raise UsageError(str(exc)) from None
    for w in ld.warnings:
        print(f"elsync identify: warning: {w}", file=sys.stderr)
    print(ident_logs.table(ld, fit))
    print(f"identified in {time.perf_counter() - t0:.2f} s")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        modelfile.write(args.out, fit, ld.logs, args.holdout)
        print(f"model file: {args.out} (in a config: params: {args.out} or params_hat: {args.out})")
    return EXIT_OK


def cmd_bench(args) -> int:
    from . import bench

    return bench.main(args)


def _live_options(p: argparse.ArgumentParser) -> None:
    from .live import DEFAULT_HOST, DEFAULT_PORT

    p.add_argument("--live", nargs="?", type=_live_address, const=(DEFAULT_HOST, DEFAULT_PORT),
                   metavar="[HOST:]PORT", help="serve the log's topics live on a Foxglove WebSocket (default "
                   f"{DEFAULT_HOST}:{DEFAULT_PORT}; extra 'live'), outside the loop; read-only unless the "
                   "config lists live.tunable keys (then they are parameters a client may set within bounds)")
    p.add_argument("--live-public", action="store_true", help="allow --live on a non-loopback address (the "
                   "stream is not authenticated)")


def _run_options(p: argparse.ArgumentParser) -> None:
    """The overrides every verb that runs a scenario takes."""
    p.add_argument("--no-sync", action="store_true", help="set every delta_ij to 0")
    p.add_argument("--duration", type=_duration, metavar="S", help="override the run length (s)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="elsync", description="Output-feedback synchronization of networked "
                                "Euler-Lagrange systems under time-varying delay.")
    sub = p.add_subparsers(dest="verb", metavar="COMMAND")
    sub.required = True

    s = sub.add_parser("sim", help="simulate a whole network offline", description="Simulate every agent of "
                       "CONFIG in one process with the live agents' control code; print the summary and write "
                       "the MCAP log.")
    s.add_argument("config", help="scenario YAML, e.g. configs/ch3_sim.yaml")
    _run_options(s)
    s.add_argument("--out", metavar="FILE.mcap", help="log file (default runs/<name>.mcap)")
    s.add_argument("--no-log", action="store_true", help="write no log")
    s.set_defaults(func=cmd_sim)

    sw = sub.add_parser("sweep", help="run a grid of variants of a scenario (and random delay realizations)",
                        description="Simulate every variant of CONFIG in the product of the --set axes (times "
                        "--seeds random delay realizations) and write DIR/results.csv (one row per variant: "
                        "the swept keys, seed, the metrics of elsync sim, the outcome against --error-bound and "
                        "holds/fails of every gain condition check-gains decides) and DIR/sweep.json. KEY: a config "
                        "path such as alpha, gains.k3, gains.k3[1], links[0].k3, links[*].delay.amp, "
                        "agents[0].params.p1 (list indices 0-based, [*] every element). VALUES: a,b,c | a:b:n | "
                        "a:b:n:log | [v1,v2];[w1,w2] for vectors.")
    sw.add_argument("config", nargs="?", help="scenario YAML")
    sw.add_argument("--set", action="append", metavar="KEY=VALUES", help="a swept axis (repeat for a grid)")
    sw.add_argument("--seeds", type=int, default=0, metavar="N", help="N random delay realizations per variant")
    sw.add_argument("--duration", type=_duration, metavar="S", help="override the run length (s)")
    sw.add_argument("--out", metavar="DIR", help="output directory (default runs/sweep-<config name>)")
    sw.add_argument("--resume", metavar="DIR", help="finish the sweep in DIR (skips finished chunks)")
    sw.add_argument("--workers", type=int, metavar="N", help="run on a local Dask cluster of N processes "
                    "(extra 'cluster')")
    sw.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask cluster, e.g. tcp://host:8786")
    sw.add_argument("--chunk", type=int, metavar="N", help="variants per chunk (default: ~4 M agent-ticks)")
    sw.add_argument("--error-bound", type=float, metavar="E", help="rms_e_last5s (deg in joint space, mm in task "
                    "space) past which a run that did not diverge is 'above bound', not 'converged' (default: the "
                    "sweep file's error_bound, else 10)")
    sw.set_defaults(func=cmd_sweep)

    tu = sub.add_parser("tune", help="search gains (any numeric config keys) with Optuna within the device limits",
                        description="Search the --set keys of CONFIG with Optuna (TPE with constraints by default): "
                        "each trial runs the scenario over --seeds random delay variants in the links' bounds on "
                        "the batched engine and scores the mean of --objective; trials that diverge or command "
                        "more than the device's limits before any clamp are infeasible. Writes DIR/best.yaml, "
                        "DIR/trials.csv, DIR/tune.png (extra 'plot') and the Optuna journal DIR/study.journal, "
                        "then runs check-gains on best.yaml and compares it with CONFIG on held-out delay "
                        "variants. Needs Optuna (extra 'tune'). KEY: as elsync sweep --set (gains.k3 every axis, "
                        "gains.k3[1] one axis, links[0].k3 one link).")
    tu.add_argument("config", help="scenario YAML")
    tu.add_argument("--set", action="append", metavar="KEY=LO:HI[:log]", help="a searched key and its bounds "
                    "(repeat for more keys)")
    tu.add_argument("--trials", type=int, default=100, metavar="N", help="trials in the study (default 100; with "
                    "--resume the study is completed to N)")
    tu.add_argument("--timeout", type=float, metavar="S", help="stop starting trials after S seconds")
    tu.add_argument("--seeds", type=int, default=3, metavar="S", help="random delay variants per trial (seeds "
                    "0..S-1; default 3)")
    tu.add_argument("--duration", type=_duration, metavar="S", help="override the run length (s)")
    tu.add_argument("--objective", default="rms_e_last5s", metavar="NAME", help="the metric to minimize, averaged "
                    "over the variants: rms_e_last5s (default: the worst agent's RMS error over the last 5 s), "
                    "max_e_last5s, mean_sync_err, early_spread, peak_tau")
    tu.add_argument("--sampler", default="tpe", metavar="NAME", help="tpe (default, with constraints), random, "
                    "qmc, nsga2 (constraints), gp (constraints; needs scipy, torch), cmaes (needs cmaes)")
    tu.add_argument("--seed", type=int, metavar="N", help="the sampler's random seed")
    tu.add_argument("--start", action="append", metavar="KEY=VALUE", help="the first trial's value of a key "
                    "(e.g. published gains)")
    tu.add_argument("--model", metavar="FILE", help="an identified model (elsync identify): its params: replace "
                    "the agents' plant parameters")
    tu.add_argument("--holdout", type=int, default=8, metavar="H", help="delay variants the study never sees to "
                    "compare best.yaml with CONFIG on (default 8; 0: none)")
    tu.add_argument("--out", metavar="DIR", help="output directory (default runs/tune-<config name>)")
    tu.add_argument("--resume", action="store_true", help="continue the study in DIR")
    tu.add_argument("--workers", type=int, metavar="N", help="run trials on a local Dask cluster of N processes "
                    "(extra 'cluster')")
    tu.add_argument("--scheduler", metavar="ADDRESS", help="run trials on a Dask cluster, e.g. tcp://host:8786")
    tu.set_defaults(func=cmd_tune)

    g = sub.add_parser("check-gains", help="evaluate the gain conditions of Theorems 3.1, 4.2, 5.1",
                       description="Report each gain condition checkable from CONFIG as holds / fails / not "
                       "checkable, with the numbers on both sides.")
    g.add_argument("config")
    g.set_defaults(func=cmd_check_gains)

    a = sub.add_parser("agent", help="run one live agent (one per machine)",
                       description="Run agent ID of CONFIG: agree a common start with its peers, then drive its "
                       "device at 1 kHz, exchanging delayed filter outputs over UDP; log to MCAP.")
    a.add_argument("--config", required=True)
    a.add_argument("--id", required=True, type=int, help="this agent's id in the config")
    a.add_argument("--out", metavar="FILE", help="log file (default runs/<name>-agent<id>.mcap)")
    _run_options(a)
    a.add_argument("--no-realtime", action="store_true", help="no SCHED_FIFO / memory locking")
    a.add_argument("--cpu", type=int, metavar="N", help="pin the loop to CPU N (with real-time settings)")
    a.add_argument("--phase-us", type=float, default=0.0, metavar="US",
                   help="wake this many microseconds after each tick's instant (agents sharing a machine)")
    _live_options(a)
    a.add_argument("--live-forward", metavar="NAME", help=argparse.SUPPRESS)  # launch's shared aggregator
    a.set_defaults(func=cmd_agent)

    la = sub.add_parser("launch", help="run every agent as a process on this machine (loopback)",
                        description="Start one agent process per configured agent on loopback with simulated "
                        "devices, wait for them, print the summary plus timing and network figures.")
    la.add_argument("config")
    _run_options(la)
    la.add_argument("--out", metavar="DIR", help="log directory (default runs/<name>-live)")
    la.add_argument("--no-realtime", action="store_true", help="agents without SCHED_FIFO / memory locking")
    _live_options(la)
    la.set_defaults(func=cmd_launch)

    d = sub.add_parser("demo", help="the thesis's Touch experiment (ch. 3) as three processes, ~20 s",
                       description="Run configs/ch3_exp.yaml with simulated Touch devices as three agent "
                       "processes for about 20 s, then say where the logs are.")
    d.add_argument("--duration", type=_duration, default=20.0, metavar="S")
    d.add_argument("--out", metavar="DIR", default="runs/demo")
    _live_options(d)
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("replay", help="summarize logs; export CSV; recover a cut log; re-run the law bit for bit",
                       description="Print what LOG... (one per agent of a live run, or a simulation) say: agents, "
                       "ticks, overruns, per-link requested vs realized delay, datagrams, late samples, tracking "
                       "and sync errors. Reads logs whose writer was killed (every complete chunk).")
    r.add_argument("logs", nargs="+", metavar="LOG")
    r.add_argument("--csv", metavar="DIR", help="export every topic as CSV into DIR")
    r.add_argument("--recover", metavar="OUT", help="write a valid, indexed copy of a cut LOG to OUT")
    r.add_argument("--rerun", action="store_true", help="re-run the control law from the log and check that the "
                   "commands equal the logged ones bit for bit (exit 1 on a mismatch)")
    r.set_defaults(func=cmd_replay)

    v = sub.add_parser("view", help="serve recorded logs to Foxglove with play, pause, seek and speed",
                       description="Serve LOG... (the agents of one run, or a simulation) on one timeline over a "
                       "Foxglove WebSocket with playback control; open ws://HOST:PORT in Foxglove. Runs until "
                       "Ctrl-C. Needs foxglove-sdk (extra 'live').")
    v.add_argument("logs", nargs="+", metavar="LOG")
    v.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0: any free port)")
    v.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    v.add_argument("--live-public", action="store_true", help="allow a non-loopback --host (not authenticated)")
    v.add_argument("--speed", type=float, default=1.0, help="initial playback speed (the app can change it)")
    v.set_defaults(func=cmd_view)

    pl = sub.add_parser("plot", help="thesis-style figures of one or more logs (sync on/off side by side)",
                        description="Write PNG figures of LOG...: positions with the desired trajectory, tracking "
                        "and sync errors, estimates, control inputs. Per-agent logs of one run are merged; a "
                        "sync-on and a sync-off run are drawn side by side. Needs matplotlib (extra 'plot').")
    pl.add_argument("logs", nargs="+", metavar="LOG")
    pl.add_argument("--out", required=True, metavar="DIR")
    pl.add_argument("--label", action="append", metavar="TEXT", help="a label per run, in order")
    pl.set_defaults(func=cmd_plot)

    rp = sub.add_parser("reproduce", help="run the five thesis scenarios sync on/off: figures and a table",
                        description="Simulate the five thesis scenarios with sync on and off, write figures per "
                        "scenario and RESULTS.md with the metrics. Needs matplotlib (extra 'plot').")
    rp.add_argument("--out", default="reproduce", metavar="DIR")
    rp.add_argument("--duration", type=_duration, metavar="S", help="override every run's length (s)")
    rp.add_argument("--logs", action="store_true", help="also write the MCAP logs (about 300 MB)")
    rp.set_defaults(func=cmd_reproduce)

    dv = sub.add_parser("device", help="check a 3D Systems Touch before the first run (elsync device check)",
                        description="Device tools.")
    dsub = dv.add_subparsers(dest="device_verb", metavar="VERB")
    dsub.required = True
    dc = dsub.add_parser(
        "check", help="check a Touch: library, init, calibration, servo rate, live readout, torque signs",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Check a 3D Systems Touch through the OpenHaptics HD library: one row per check (ok, WARN\n"
        "or FAILED with what to do), stopping at the first failure that makes the rest impossible:\n"
        "  1. the library loads\n"
        "  2. environment: GTDD_HOME and its config/<name>.config (sudo drops GTDD_HOME)\n"
        "  3. device node: /dev/ttyACM* or /dev/hidraw* of the Touch, readable and writable by you\n"
        "  4. the device initializes\n"
        "  5. calibration style and state\n"
        "  6. servo rate: period p50 / p99 / max and rate (Hz) over --seconds; a steady 700-900 Hz\n"
        "     (a USB Touch) passes: an agent's loop follows the device clock\n"
        "  7. live readout: joint angles, then position\n"
        "  8. with --torque-test: a small pulse per joint, sign of the motion",
        epilog="exit codes: 0 all ok (warnings allowed), 1 a check failed (a device problem),\n"
        "            2 bad usage or a library that cannot be loaded\n\n"
        "device name: some Linux setups need the name configured with Touch_Setup (\"Default Device\"),\n"
        "some (the 2022 drivers with a custom name) need HD_DEFAULT_DEVICE: --name default.\n\n"
        "examples:\n"
        "  elsync device check --library /usr/lib/libHD.so --name \"Default Device\"\n"
        "  elsync device check --library /usr/lib/libHD.so --name default\n"
        "  elsync device check --config lab.yaml --id 2 --torque-test --report r.json")
    src = dc.add_mutually_exclusive_group()
    src.add_argument("--library", metavar="L", help="the HD library (default libHD.so, found by the loader: "
                     "LD_LIBRARY_PATH, /usr/lib)")
    src.add_argument("--config", metavar="C", help="take library and name from agent --id's device: section "
                     "(type touch) of this scenario")
    dc.add_argument("--id", type=int, metavar="I", help="the agent of --config")
    dc.add_argument("--name", metavar="N", help="device name configured with Touch_Setup (default \"Default "
                    "Device\", or the config's); the word default passes HD_DEFAULT_DEVICE (NULL) to hdInitDevice: "
                    "some Linux setups need the configured name, some (the 2022 drivers with custom names) "
                    "need HD_DEFAULT_DEVICE")
    dc.add_argument("--seconds", type=_duration, default=5.0, metavar="S",
                    help="servo-rate measurement (default 5 s)")
    dc.add_argument("--readout", type=_duration, default=3.0, metavar="S",
                    help="live readout per phase, joint angles then position (default 3 s)")
    dc.add_argument("--torque-test", action="store_true", help="pulse each joint with at most 0.05 N m for up "
                    "to 0.3 s and report the sign of the motion (the arm moves: keep it clear)")
    dc.add_argument("--report", metavar="FILE", help="write every check and measured value (device, servo "
                    "periods and rate, readouts, torque signs, the machine, user, groups, GTDD_HOME, device nodes) "
                    "as JSON to FILE, also when a check fails: attach it to a bug report")
    dc.set_defaults(func=cmd_device_check)

    ex = sub.add_parser("excite", help="run one agent's device alone along an excitation designed for its model",
                        description="Design a Fourier excitation (minimum condition number of the model's "
                        "regressor within the joint ranges, speed and torque limits), run agent I's device "
                        "along it from its current posture (position loop without velocity measurement), "
                        "log q and the applied torque to MCAP; stops with zero output near a limit.")
    ex.add_argument("config")
    ex.add_argument("--id", type=int, required=True, help="the agent whose device to excite")
    ex.add_argument("--duration", type=_duration, default=60.0, metavar="S",
                    help="excitation time without the ramps (default 60 s)")
    ex.add_argument("--periods", type=int, default=12, metavar="N",
                    help="periods of the trajectory in it (default 12: a 5 s period)")
    ex.add_argument("--harmonics", type=int, default=5, help=argparse.SUPPRESS)
    ex.add_argument("--out", default=None, metavar="LOG", help="log file (default runs/<name>-agent<I>-excite.mcap)")
    ex.set_defaults(func=cmd_excite)

    idf = sub.add_parser("identify", help="estimate a model's parameters from excitation logs",
                         description="Weighted least squares on zero-phase filtered derivatives, friction >= 0 "
                         "and M(q) positive definite over the joint ranges; prints the table and writes a "
                         "model file that configs take as params: FILE / params_hat: FILE.")
    idf.add_argument("logs", nargs="+", metavar="LOG")
    idf.add_argument("--model", default=None, metavar="M", help="the model (default: the logs' own)")
    idf.add_argument("--id", type=int, default=None, help="the agent, if a log holds several")
    idf.add_argument("--holdout", type=float, default=0.0, metavar="FRACTION",
                     help="keep the last FRACTION of each log out of the fit and report its torque error")
    idf.add_argument("--max-cond", type=float, default=100.0, metavar="C",
                     help="refuse logs whose scaled regressor's condition number is above C (default 100)")
    idf.add_argument("--out", default=None, metavar="FILE", help="write the model file (YAML)")
    idf.set_defaults(func=cmd_identify)

    b = sub.add_parser("bench", help="benchmarks (simulator speed, per-tick cost)",
                       description="Measure and print benchmark numbers; not a test.")
    b.add_argument("what", choices=("sim", "tick", "sweep"), help="sim: ch3_sim speed with and without the log; "
                   "tick: per-tick cost of one agent's control step; sweep: ch3_sim variants on all cores")
    b.add_argument("--config", default=None, help="scenario (default configs/ch3_sim.yaml)")
    b.add_argument("--repeat", type=int, default=3, help="repetitions (best is reported)")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    from .config import ConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"elsync: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except UsageError as exc:
        print(f"elsync {args.verb}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("elsync: interrupted", file=sys.stderr)
        return EXIT_FAULT


if __name__ == "__main__":
    sys.exit(main())
