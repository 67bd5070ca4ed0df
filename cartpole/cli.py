"""The `cartpole` command."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

METHOD_CHOICES = ("dsmc", "dtsmc", "adtsmc", "astdtsmc")
SCENARIO_CHOICES = ("nominal", "robust", "none")


def method_argument(text: str) -> str:
    """A control law by name (dsmc ... astdtsmc) or by its FMU code (1 ... 4)."""
    from controller import METHOD_CODES

    name = text.strip().lower()
    if name.isdigit() and int(name) in METHOD_CODES:
        return METHOD_CODES[int(name)]
    if name in METHOD_CHOICES:
        return name
    raise argparse.ArgumentTypeError(
        f"method {text!r} is not allowed: choose one of "
        + ", ".join(f"{n} ({c})" for c, n in METHOD_CODES.items()))


def _add_method_option(p, default, help_default=None):
    p.add_argument("--method", type=method_argument, default=default, metavar="METHOD",
                   help="control law: dsmc, dtsmc, adtsmc, astdtsmc, or its FMU code 1-4 "
                   f"(default {help_default or '%(default)s'})")


def _assignment(text: str):
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: VALUE must be a number") from None


DISCRETIZATION_CHOICES = {"explicit": 1, "implicit": 2}


def _add_super_twisting_options(p):
    p.add_argument("--discretization", choices=tuple(DISCRETIZATION_CHOICES),
                   default="explicit", help="of ASTDTSMC's super-twisting term (default "
                   "%(default)s, the paper's forward Euler)")
    p.add_argument("--u-max", type=float, default=0.0, help="force limit of the controller "
                   "[N], conditioned on by the implicit law (default 0: none)")


def _add_fmu_options(p):
    p.add_argument("--controller-fmu", default="dist/CartPoleController.fmu",
                   help="controller FMU (default %(default)s)")
    p.add_argument("--plant-fmu", default="dist/CartPolePlant.fmu",
                   help="plant FMU (default %(default)s)")


def cmd_simulate(args) -> int:
    from .case import Case, PHYSICAL_PARAMETERS
    from .inprocess import simulate_inprocess
    from .master import STREAM_BUFFER_STEPS, CoSimulation
    from .results import indices, write_csv
    import plant

    gains, plant_values = {}, {}
    plant_names = set(PHYSICAL_PARAMETERS + plant.INITIAL_STATE_PARAMETERS
                      + plant.PERTURBATION_PARAMETERS)
    gains.update(discretization=DISCRETIZATION_CHOICES[args.discretization], u_max=args.u_max)
    for name, value in args.set:
        (plant_values if name in plant_names else gains)[name] = value
    case = Case(args.method, args.scenario, stop_time=args.stop_time, step=args.step,
                substeps=args.substeps, gains=gains, plant=plant_values)
    if args.inprocess:
        result = simulate_inprocess(case)
        write_csv(result, args.out)
        values = indices(result)
    else:                                # streamed: memory does not grow with the horizon
        with CoSimulation(case, args.controller_fmu, args.plant_fmu,
                          buffer_steps=STREAM_BUFFER_STEPS) as sim:
            values = sim.stream(args.out)
    for key, value in values.items():
        print(f"{key:18s} {value:.6g}")
    print(f"wrote {args.out} ({case.n_steps + 1} rows)")
    return 0


def cmd_reproduce(args) -> int:
    from .reproduce import reproduce

    report = reproduce(args.out, args.stop_time, args.controller_fmu, args.plant_fmu)
    print(f"wrote {report.parent}/indices.csv, figures and {report}")
    return 0


def cmd_bench(args) -> int:
    from .bench import main as bench_main

    return bench_main(args)


def cmd_describe(args) -> int:
    from .describe import variable_table

    print(variable_table(args.fmu))
    return 0


def _fault(text: str):
    """``NAME=SECONDS`` of ``--fault``; the name is checked by HilConfig (one list of faults)."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: write NAME=SECONDS, "
                                         "e.g. estop_at=2")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: the value after = must be "
                                         "a number") from None


def cmd_hil(args) -> int:
    import faulthandler
    import json

    from .hil.master import HilConfig, progress_line, run_hil, summary_beside
    from controller import METHOD_CODES

    method_code = None if args.method is None else {
        n: c for c, n in METHOD_CODES.items()}[args.method]
    # Every value is checked here, before anything is created on disk.
    cfg = HilConfig(rig=args.rig, controller=args.controller_fmu, preset=args.preset,
                    method=method_code, rate=args.rate, duration=args.duration, log=args.log,
                    summary=args.summary or summary_beside(args.log), clock=args.clock,
                    plots=not args.no_plots,
                    max_overruns=args.max_overruns, watchdog_periods=args.watchdog_periods,
                    seed=args.seed, faults=dict(args.fault),
                    discretization=DISCRETIZATION_CHOICES[args.discretization], u_max=args.u_max,
                    priority=args.priority)
    try:
        faulthandler.enable()            # a crash in native code still says where it was
    except (ValueError, OSError):        # stderr is no file (captured): nothing to tell
        pass

    def progress(p):
        print(progress_line(p), file=sys.stderr, flush=True)

    summary = run_hil(cfg, progress=progress)
    print(json.dumps(summary, indent=2))
    files = summary["files"]
    print(f"hil: stop: {summary['stop_reason']}; wrote {files['log']}, {files['summary']}"
          + "".join(f", {png}" for png in files.get("plots", [])), file=sys.stderr)
    return 0 if summary["stop_reason"] == "duration reached" else 3


def cmd_rig_emulator(args) -> int:
    from .hil.protocol import RigNode

    faults = {k: v for k, v in (("silent_after", args.silent_after),
                                ("corrupt_after", args.corrupt_after),
                                ("delay_after", args.delay_after), ("delay_ms", args.delay_ms),
                                ("duplicate_every", args.duplicate_every),
                                ("glitch_at", args.glitch_at), ("estop_at", args.estop_at))
              if v is not None}
    node = RigNode(args.host, args.port, place_deg=args.place_deg, faults=faults,
                   duration=args.duration, priority=args.priority)
    print(f"rig-emulator listening on udp://{args.host}:{node.port}", flush=True)
    node.serve(args.duration)
    return 0


def _axis_values(text: str):
    axis, sep, values = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r} is not AXIS=V1,V2,...")
    try:
        return axis, [float(v) for v in values.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: the values must be numbers") from None


def cmd_sweep(args) -> int:
    from .sweep import Study, run_study

    if args.study:
        study = Study.from_file(args.study)
    else:
        fields = {"methods": args.methods.split(","), "grid": dict(args.grid),
                  "ranges": dict(args.range), "samples": args.samples, "horizon": args.horizon,
                  "theta_tol_deg": args.theta_tol_deg, "x_limit": args.x_limit,
                  "settle_s": args.settle_s}
        study = Study(**fields)
    if args.seed is not None:
        study.seed = args.seed
    try:
        run_study(study, args.out, workers=args.workers, scheduler=args.scheduler,
                  resume=args.resume, controller_fmu=args.controller_fmu,
                  plant_fmu=args.plant_fmu,
                  map_axes=args.map_axes.split(",") if args.map_axes else None)
    except KeyboardInterrupt:
        print(f"interrupted: the finished runs are in {args.out}/results.csv; the same command "
              "with --resume runs the rest", file=sys.stderr)
        return 130
    print((Path(args.out) / "table.md").read_text())
    print(f"wrote {args.out}/results.csv, table.md, success_map.png, iae_distribution.png")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cartpole", description="Sliding-mode control of the "
                                     "cart pole through FMUs (Mobayen et al., ISA Trans. 2018).")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="run one case through the FMUs")
    _add_method_option(p, "astdtsmc")
    p.add_argument("--scenario", choices=SCENARIO_CHOICES, default="nominal")
    p.add_argument("--stop-time", type=float, default=10.0, help="horizon [s]")
    p.add_argument("--step", type=float, default=1e-3,
                   help="communication step and sample period [s]")
    p.add_argument("--substeps", type=int, default=4, help="plant RK4 steps per step")
    p.add_argument("--set", type=_assignment, action="append", default=[], metavar="NAME=VALUE",
                   help="an FMU parameter (controller gain or plant parameter); repeatable")
    p.add_argument("--inprocess", action="store_true",
                   help="run the same loop in-process, without FMUs")
    p.add_argument("--out", default="run.csv", help="result CSV (default %(default)s)")
    _add_fmu_options(p)
    _add_super_twisting_options(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("reproduce", help="the paper's simulation study through the FMUs")
    p.add_argument("--out", default="results", help="output folder (default %(default)s)")
    p.add_argument("--stop-time", type=float, default=10.0, help="horizon [s]")
    _add_fmu_options(p)
    p.set_defaults(func=cmd_reproduce)

    from .hil.presets import PRESETS

    p = sub.add_parser("hil", help="the controller FMU against a rig (sim or a UDP DAQ node)")

    def one_line_errors(parser):
        # A bad option is one line naming it, as the errors the run itself finds.
        def error(message):
            parser.exit(2, f"{parser.prog}: error: {message}\n")
        parser.error = error

    from .hil import RESULTS_DIR
    from .hil.rig import PRIORITIES
    from .hil.rigs.sim import FAULTS

    one_line_errors(p)
    p.add_argument("--rig", default="sim", help="sim (the rig physics in-process) or "
                   "udp://HOST:PORT (a DAQ node, e.g. cartpole rig-emulator) "
                   "(default %(default)s)")
    p.add_argument("--controller-fmu", default="dist/CartPoleController.fmu",
                   help="controller FMU (default %(default)s)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="catch",
                   help="; ".join(f"{k}: {v.description}" for k, v in sorted(PRESETS.items()))
                   + " (default %(default)s)")
    _add_method_option(p, None, "the preset's, astdtsmc")
    p.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz] "
                   "(default %(default)s)")
    p.add_argument("--duration", type=float, default=10.0, help="run time [s] "
                   "(default %(default)s)")
    p.add_argument("--log", default=str(RESULTS_DIR / "hil.csv"),
                   help="streamed per-period log (CSV); the PNGs go beside it, "
                   "<log>_angle.png etc. (default %(default)s)")
    p.add_argument("--summary", help="summary JSON file (default: beside the log, "
                   "<log>_summary.json)")
    p.add_argument("--clock", choices=("real", "virtual"), default="real",
                   help="virtual: as fast as it computes (sim rig only) (default %(default)s)")
    p.add_argument("--max-overruns", type=int, default=10,
                   help="consecutive missed periods that stop the run (default %(default)s)")
    p.add_argument("--watchdog-periods", type=int, default=2,
                   help="periods without a fresh sensor sample that stop the run "
                   "(default %(default)s)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the sim rig's jitter (default %(default)s)")
    _add_super_twisting_options(p)
    p.add_argument("--fault", type=_fault, action="append", default=[], metavar="NAME=SECONDS",
                   help="sim rig fault injection, repeatable: "
                   + ", ".join(f"{k} ({v})" for k, v in FAULTS.items()) + " (default: none)")
    p.add_argument("--no-plots", action="store_true",
                   help="skip the PNG plots (default: plots are written)")
    p.add_argument("--priority", choices=PRIORITIES, default="realtime",
                   help="realtime: the loop under SCHED_FIFO when the system permits it, "
                   "else as normal (the summary says which) (default %(default)s)")
    p.set_defaults(func=cmd_hil)

    p = sub.add_parser("rig-emulator", help="the rig physics behind a UDP DAQ node, real time; "
                       "serves one master after another")
    one_line_errors(p)
    p.add_argument("--port", type=int, default=9000,
                   help="UDP port, 0: any free one (default %(default)s)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default %(default)s)")
    p.add_argument("--place-deg", type=float, metavar="DEG",
                   help="the operator holds the pole this far from upright after homing and "
                        "lets go at arming, a catch (default: it stays hanging)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after this many seconds (default: run until Ctrl-C)")
    for name, help_ in (("silent-after", "stop answering S s after a session's first read "
                         "(default: never)"),
                        ("corrupt-after", "corrupt every reply after S s (default: never)"),
                        ("delay-after", "delay every reply after S s (default: never)"),
                        ("delay-ms", "the delay of --delay-after [ms] (default 5)"),
                        ("duplicate-every", "send every N-th reply twice (default: never)"),
                        ("glitch-at", "make the pole counter jump at S s (default: never)"),
                        ("estop-at", "press the emergency stop at S s (default: never)")):
        p.add_argument(f"--{name}", type=float, help=help_, metavar={
            "delay-ms": "MS", "duplicate-every": "N"}.get(name, "S"))
    p.add_argument("--priority", choices=PRIORITIES, default="realtime",
                   help="realtime: serve under SCHED_FIFO when the system permits it "
                   "(default %(default)s)")
    p.set_defaults(func=cmd_rig_emulator)

    p = sub.add_parser("sweep", help="a robustness study: many co-simulations on Dask")
    p.add_argument("--study", help="the study as a TOML file (fields of cartpole.sweep.Study)")
    p.add_argument("--methods", default="dsmc,dtsmc,adtsmc,astdtsmc")
    p.add_argument("--grid", type=_axis_values, action="append", default=[],
                   metavar="AXIS=V1,V2,...", help="grid values of an axis (theta0_deg, "
                   "m_p_err_pct, m_c_err_pct, L_err_pct, dist_amp, dist_freq); repeatable")
    p.add_argument("--range", type=_axis_values, action="append", default=[],
                   metavar="AXIS=LOW,HIGH", help="sampling range of an axis (with --samples)")
    p.add_argument("--samples", type=int, default=0, help="random points per method")
    p.add_argument("--seed", type=int, help="seed of the random points")
    p.add_argument("--horizon", type=float, default=10.0, help="stop time of each run [s]")
    p.add_argument("--theta-tol-deg", type=float, default=2.0)
    p.add_argument("--x-limit", type=float, default=10.0)
    p.add_argument("--settle-s", type=float, default=2.0)
    p.add_argument("--out", default="sweep", help="output folder (default %(default)s)")
    p.add_argument("--workers", type=int, help="LocalCluster workers (default: one per core)")
    p.add_argument("--scheduler", help="address of a running dask scheduler, e.g. tcp://HOST:8786")
    p.add_argument("--resume", action="store_true", help="skip the runs already in results.csv")
    p.add_argument("--map-axes", help="the two axes of the success map, e.g. theta0_deg,dist_amp")
    _add_fmu_options(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("describe", help="print an FMU's variables as a Markdown table")
    p.add_argument("fmu", help="path of the .fmu file")
    p.set_defaults(func=cmd_describe)

    p = sub.add_parser("bench", help="cost per step: in-process, our master, simulate_ssp, "
                       "libcosim; peak memory of a long run")
    p.add_argument("--stop-time", type=float, default=10.0, help="horizon of one run [s]")
    p.add_argument("--repeat", type=int, default=5, help="runs per row (median)")
    p.add_argument("--rss-stop-time", type=float, default=600.0,
                   help="horizon of the peak-memory run [s] (default %(default)s)")
    p.add_argument("--json", help="also write the figures as JSON")
    _add_fmu_options(p)
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"cartpole {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
