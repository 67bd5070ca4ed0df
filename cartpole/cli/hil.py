"""``cartpole hil``: the controller FMU against a rig (the sim rig, a UDP DAQ node, a card)."""
from __future__ import annotations

import argparse
import sys

from plant import interface

from cartpole.cli.view import add_live_options, start_live
from cartpole.cli.common import (count, positive, share, whole, INCOMPLETE_STATUS, UsageError,
                                 add_key_file_option, add_method_option, add_super_twisting_options, check_fmu,
                                 check_output_file, ExitStatus)
from cartpole.cosim import paths

__all__ = ["add_parser", "run"]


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


def add_parser(sub, **fmt) -> None:
    """The ``hil`` subcommand and its options."""
    from cartpole.hil import RESULTS_DIR
    from cartpole.hil.loop import LATE_RUN_SHARE, LATENESS_SHARE, SILENCE_SHARE
    from cartpole.hil.master import HilConfig
    from cartpole.hil.presets import PRESETS
    from cartpole.hil.rig import PRIORITIES
    from cartpole.hil.rigs.sim import FAULTS
    from controller.estimators import MASTER_ESTIMATORS

    p = sub.add_parser("hil", help="the controller FMU against a rig (sim, a UDP DAQ node or "
                       "a DAQ card)", **fmt)
    add_live_options(p)
    p.add_argument("--rig", default="sim", help="sim (the rig physics in-process, the "
                   "calibrated IP02), sim:RIGFILE (calibrated from a rig file), "
                   "udp://HOST:PORT (a DAQ node, e.g. cartpole rig-emulator), "
                   "nidaqmx:RIGFILE (an NI card), comedi:RIGFILE (a Linux Comedi card); "
                   "examples/rigs/ has rig files (default %(default)s)")
    p.add_argument("--rig-file", metavar="RIGFILE",
                   help="udp rigs: the rig file the node runs with (cartpole rig-emulator "
                   "--rig-file), for its calibration and nominal model (default: the "
                   "calibrated IP02, as the emulator's default)")
    p.add_argument("--controller-fmu", default=paths.CONTROLLER_FMU,
                   help=f"controller FMU (default {paths.default_help('controller')})")
    p.add_argument("--preset", choices=sorted(PRESETS), default="catch",
                   help="; ".join(f"{k}: {v.description}" for k, v in sorted(PRESETS.items()))
                   + " (default %(default)s)")
    add_method_option(p, None, "the preset's, astdtsmc")
    p.add_argument("--rate", type=positive, default=1000.0, help="loop rate [Hz] "
                   "(default %(default)s)")
    p.add_argument("--stop-time", type=positive, default=10.0, dest="duration", metavar="S",
                   help="run time [s] (default %(default)s)")
    p.add_argument("--duration", dest="old_duration", help=argparse.SUPPRESS)
    p.add_argument("--log", metavar="FILE",
                   help="streamed per-period log (CSV), replaced if it exists; the PNGs go "
                   "beside it, <log>_angle.png etc. (default: a new name each run, "
                   f"{RESULTS_DIR}/hil-YYYYmmdd-HHMMSS-PID.csv, local time and process id)")
    p.add_argument("--summary", help="summary JSON file (default: beside the log, "
                   "<log>_summary.json)")
    p.add_argument("--clock", choices=("real", "virtual"), default="real",
                   help="virtual: as fast as it computes (sim rig only) (default %(default)s)")
    bounds = HilConfig().timing()        # the defaults, derived from the pole's time constant
    tau_ms = bounds.tau_s * 1e3
    p.add_argument("--max-silence", type=positive, metavar="S",
                   help="sensor silence [s]: no fresh sample for this long stops the run "
                   f"(default {bounds.max_silence_s:.4f}, {SILENCE_SHARE:g} of the pole's "
                   f"time constant of {tau_ms:.0f} ms)")
    p.add_argument("--max-lateness", type=positive, metavar="S",
                   help="accumulated lateness [s]: this much time lost beyond the schedule "
                   "(stalls, skipped deadlines) over the last time constant stops the run (default "
                   f"{bounds.max_lateness_s:.4f}, {LATENESS_SHARE:g} of {tau_ms:.0f} ms)")
    p.add_argument("--max-late-periods", type=count, metavar="N",
                   help="consecutive late periods (overruns) that stop the run (default: as "
                   f"many as fill {LATE_RUN_SHARE:g} of the time constant, "
                   f"{bounds.max_late_periods} at 1000 Hz)")
    for old in ("--max-overruns", "--watchdog-periods"):
        p.add_argument(old, dest=old[2:].replace("-", "_"), help=argparse.SUPPRESS)
    p.add_argument("--seed", type=whole, default=0,
                   help="seed of the sim rig's jitter (default %(default)s)")
    add_super_twisting_options(p)
    p.add_argument("--estimator", choices=MASTER_ESTIMATORS, default=None,
                   help="the pole rate and cart speed from the encoder counts: difference "
                   "(filtered differences, 40 Hz), kalman (steady-state kinematic Kalman filters), "
                   "model (a Kalman filter of the linearized cart pole driven by the force "
                   "applied, within 30 deg of upright, kalman outside); docs: explanation/"
                   "lqr-estimation.md (default: the preset's, model, its gains' own)")
    p.add_argument("--coulomb-compensation", type=share, default=None, metavar="SHARE",
                   help="the share (0 to 1) of the rig file's F_coulomb the master adds while the "
                   "FMU balances; docs: explanation/rig-presets.md (default: the preset's, "
                   f"{PRESETS['catch'].coulomb_compensation:g})")
    p.add_argument("--fault", type=_fault, action="append", default=[], metavar="NAME=SECONDS",
                   help="sim rig fault injection, repeatable: "
                   + ", ".join(f"{k} ({v})" for k, v in FAULTS.items()) + " (default: none)")
    p.add_argument("--no-plots", action="store_true",
                   help="skip the PNG plots (default: plots are written)")
    p.add_argument("--priority", choices=PRIORITIES, default="realtime",
                   help="realtime: the loop under SCHED_FIFO when the system permits it, "
                   "else as normal (the summary says which) (default %(default)s)")
    add_key_file_option(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Check every option, then run the loop; status 3 when it stopped early."""
    import faulthandler
    import json

    from cartpole.hil.master import HilConfig, force_line, progress_line, run_hil, summary_beside

    if args.old_duration is not None:
        raise UsageError("--duration is now --stop-time, as in every other subcommand")
    # The period counts of before are bounds in time now (README, "Safety bounds and timing").
    if args.watchdog_periods is not None:
        raise UsageError(f"--watchdog-periods {args.watchdog_periods} is replaced by "
                         "--max-silence S, the sensor silence in seconds (N periods at "
                         "--rate R were N/R s)")
    if args.max_overruns is not None:
        raise UsageError(f"--max-overruns {args.max_overruns} is now --max-late-periods N "
                         "(consecutive overruns, the same count)")
    method_code = None if args.method is None else interface.code("controller", "method",
                                                                   args.method)
    from cartpole.hil.master import new_log_path

    log = str(new_log_path()) if args.log is None else args.log
    check_output_file(log, "--log")
    if args.summary is not None:
        check_output_file(args.summary, "--summary")
    # Every value is checked here, before anything is created on disk.
    cfg = HilConfig(rig=args.rig, controller=args.controller_fmu, preset=args.preset,
                    method=method_code, rate=args.rate, duration=args.duration, log=log,
                    summary=args.summary or summary_beside(log), clock=args.clock,
                    plots=not args.no_plots,
                    max_silence=args.max_silence, max_lateness=args.max_lateness,
                    max_late_periods=args.max_late_periods,
                    seed=args.seed, faults=dict(args.fault),
                    discretization=interface.code("controller", "discretization", args.discretization), u_max=args.u_max,
                    priority=args.priority, key_file=args.key_file, estimator=args.estimator,
                    coulomb_compensation=args.coulomb_compensation,
                    rig_file=args.rig_file)
    check_fmu(args.controller_fmu, "controller")    # the same check as every subcommand's
    try:
        faulthandler.enable()            # a crash in native code still says where it was
    except (ValueError, OSError):        # stderr is no file (captured): nothing to tell
        pass

    def progress(p):
        print(progress_line(p), file=sys.stderr, flush=True)

    live = start_live(args, cfg)
    try:
        summary = run_hil(cfg, progress=progress, live=live)
    finally:
        if live is not None:
            live.close()
    print(json.dumps(summary, indent=2))
    files = summary["files"]
    force = force_line(summary["force"], summary["balance_start_s"])
    print(f"hil: stop: {summary['stop_reason']}; {force}; "
          f"wrote {files['log']}, {files['metadata']}, "
          f"{files['summary']}"
          + "".join(f", {png}" for png in files.get("plots", [])), file=sys.stderr)
    return ExitStatus.OK if summary["duration_reached"] else INCOMPLETE_STATUS

