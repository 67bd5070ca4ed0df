"""``cartpole sweep``: a robustness study, many co-simulations on Dask; and
``cartpole sweep-bench``: the throughput of such a study."""
from __future__ import annotations

import argparse
import math
import sys

import controller

from cartpole.cli.common import (INCOMPLETE_STATUS, RESULTS, UsageError, add_fmu_options,
                                 check_fmus, check_output_folder, count, methods_argument,
                                 non_negative_count, positive, ExitStatus, INTERRUPTED_STATUS)

__all__ = ["STUDY_OPTIONS", "add_parser", "add_bench_parser", "run", "run_bench"]


def _axis_values(text: str):
    """``AXIS=V1,V2,...`` of ``--grid`` and ``--range``: an axis and finite numbers."""
    axis, sep, values = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r} is not AXIS=V1,V2,...")
    try:
        numbers = [float(v) for v in values.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: the values must be numbers") from None
    if not all(map(math.isfinite, numbers)):
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: the values must be "
                                         "finite numbers")
    return axis, numbers



def _map_axes(text: str) -> list:
    """``AXIS1,AXIS2`` of ``--map-axes``: two different axes of the study."""
    from cartpole.studies.sweep import AXES

    axes = text.split(",")
    if len(axes) != 2 or axes[0] == axes[1] or not set(axes) <= set(AXES):
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: give two different axes "
                                         f"of {', '.join(AXES)}, e.g. theta0_deg,dist_amp")
    return axes



STUDY_OPTIONS = (("--methods", "methods"), ("--grid", "grid"), ("--range", "ranges"),
                 ("--samples", "samples"), ("--stop-time", "horizon"),
                 ("--theta-tol-deg", "theta_tol_deg"), ("--x-limit", "x_limit"),
                 ("--settle-s", "settle_s"))


def _study_defaults() -> dict:
    import dataclasses

    from cartpole.studies.sweep import Study

    return {f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()
            for f in dataclasses.fields(Study)}


def _load_study(path) -> dict:
    """The fields of the ``--study`` TOML file (:func:`cartpole.studies.sweep.read_study_file`)."""
    from cartpole.studies.sweep import read_study_file

    try:
        return read_study_file(path, "--study")
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _study_from_args(args):
    """The study of ``--study`` or of the options, checked; refuses mixing the two."""
    from cartpole.studies.sweep import Study

    given = [flag for flag, name in STUDY_OPTIONS if getattr(args, name) is not None]
    if args.study:
        if given:
            raise UsageError(f"{given[0]} is not allowed with --study: set it in the study "
                             "file (only --seed overrides the file's)")
        where = f"--study {args.study!r}"
        fields = _load_study(args.study)
    else:
        where = "the study"
        fields = {name: getattr(args, name) for _, name in STUDY_OPTIONS
                  if getattr(args, name) is not None}
        for flag, name in (("--grid", "grid"), ("--range", "ranges")):
            if name in fields:
                axes = [axis for axis, _ in fields[name]]
                twice = {a for a in axes if axes.count(a) > 1}
                if twice:
                    raise UsageError(f"{flag} {sorted(twice)[0]} is given twice: give each "
                                     "axis once")
                fields[name] = dict(fields[name])
    if args.seed is not None:
        fields["seed"] = args.seed
    try:
        study = Study(**fields)
    except ValueError as exc:
        raise UsageError(f"{where}: {exc}") from None
    return study



def add_parser(sub, **fmt) -> None:
    """The ``sweep`` subcommand and its options."""
    d = _study_defaults()
    p = sub.add_parser("sweep", help="a robustness study: many co-simulations on Dask", **fmt)
    p.add_argument("--study", metavar="FILE", help="the study as a TOML file (fields of cartpole.studies.sweep.Study) "
                   "(default: none, the options below up to --settle-s define it)")
    p.add_argument("--methods", type=methods_argument, metavar="M1,M2,...",
                   help=f"control laws, names or codes {min(controller.METHOD_CODES)}-{max(controller.METHOD_CODES)} (default: {','.join(d['methods'])})")
    p.add_argument("--grid", type=_axis_values, action="append", dest="grid",
                   metavar="AXIS=V1,V2,...", help="grid values of an axis (theta0_deg, "
                   "m_p_err_pct, m_c_err_pct, L_err_pct, dist_amp, dist_freq); repeatable "
                   "(default: none, every axis at its nominal value)")
    p.add_argument("--range", type=_axis_values, action="append", dest="ranges",
                   metavar="AXIS=LOW,HIGH", help="sampling range of an axis, with --samples; "
                   "repeatable (default: none)")
    p.add_argument("--samples", type=non_negative_count, metavar="N",
                   help=f"random points per method (default: {d['samples']}, use the grid)")
    p.add_argument("--seed", type=non_negative_count, metavar="N",
                   help=f"seed of the random points (default: {d['seed']}, or the study "
                   "file's)")
    p.add_argument("--stop-time", type=positive, dest="horizon", metavar="S",
                   help=f"horizon of each run [s] (default: {d['horizon']:g})")
    p.add_argument("--horizon", dest="old_horizon", help=argparse.SUPPRESS)
    p.add_argument("--theta-tol-deg", type=positive, dest="theta_tol_deg", metavar="DEG",
                   help=f"balanced: |theta| below this over the last --settle-s [deg] "
                   f"(default: {d['theta_tol_deg']:g})")
    p.add_argument("--x-limit", type=positive, dest="x_limit", metavar="M",
                   help=f"balanced: |x| below this over the last --settle-s [m] "
                   f"(default: {d['x_limit']:g})")
    p.add_argument("--settle-s", type=positive, dest="settle_s", metavar="S",
                   help=f"the final stretch that decides balance [s] "
                   f"(default: {d['settle_s']:g})")
    p.add_argument("--out", default=str(RESULTS / "sweep"), metavar="DIR", help="output folder")
    p.add_argument("--workers", type=count, metavar="N", help="LocalCluster workers (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="address of a running dask scheduler, e.g. "
                   "tcp://HOST:8786 (default: start a LocalCluster)")
    p.add_argument("--resume", action="store_true", help="skip the runs already in results.csv")
    p.add_argument("--map-axes", type=_map_axes, metavar="AXIS1,AXIS2",
                   help="the two axes of the success map, e.g. theta0_deg,dist_amp (default: "
                   "the first two varied)")
    add_fmu_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Run the study of ``args``; status 3 while runs are left to resume."""
    from cartpole.studies.sweep import run_study

    if args.old_horizon is not None:
        raise UsageError("--horizon is now --stop-time, as in every other subcommand")
    study = _study_from_args(args)
    out = check_output_folder(args.out)
    check_fmus(args)
    try:
        table = run_study(study, out, workers=args.workers, scheduler=args.scheduler,
                          resume=args.resume, controller_fmu=args.controller_fmu,
                          plant_fmu=args.plant_fmu, map_axes=args.map_axes,
                          command="cartpole sweep " + (f"--study {args.study}" if args.study
                                                       else "(its options)"))
    except KeyboardInterrupt:
        if (out / "results.csv").is_file():
            print(f"interrupted: the finished runs are in {out}/results.csv; the same command "
                  "with --resume runs the rest", file=sys.stderr)
        else:
            print("interrupted before any run finished: no results were written; the same "
                  "command runs the study", file=sys.stderr)
        return INTERRUPTED_STATUS
    print((out / "table.md").read_text())
    print(f"wrote {out}/results.csv, csv-metadata.json, table.md, sweep.md, success_map.png, "
          "iae_distribution.png")
    # Runs whose results were lost (run_study said so on stderr): the study is not complete.
    return INCOMPLETE_STATUS if sum(t["runs"] for t in table.values()) < len(study.runs()) else ExitStatus.OK



def add_bench_parser(sub, **fmt) -> None:
    """The ``sweep-bench`` subcommand: :func:`cartpole.studies.sweep.bench`."""
    p = sub.add_parser("sweep-bench", help="throughput of a sweep: serial against a "
                       "LocalCluster, warm and end to end", **fmt)
    p.add_argument("--runs", type=count, default=40, metavar="N", help="runs of the study")
    p.add_argument("--stop-time", type=positive, default=10.0, metavar="S",
                   help="horizon of each run [s]")
    p.add_argument("--workers", type=count, default=2, metavar="N",
                   help="LocalCluster workers")
    p.add_argument("--repeats", type=count, default=3, metavar="N",
                   help="alternating serial and cluster passes (medians)")
    add_fmu_options(p)
    p.set_defaults(func=run_bench)


def run_bench(args) -> int:
    """Check the FMUs, then measure and print the throughput."""
    from cartpole.cosim.case import Case
    from cartpole.studies.sweep import bench

    check_fmus(args)
    Case(stop_time=args.stop_time)
    bench(args.runs, args.stop_time, args.workers, args.repeats, args.controller_fmu,
          args.plant_fmu)
    return ExitStatus.OK
