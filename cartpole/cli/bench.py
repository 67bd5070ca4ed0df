"""``cartpole bench``: cost per step in four engines and the peak memory of a long run."""
from __future__ import annotations

from cartpole.cli.common import (UsageError, add_fmu_options, check_fmus, check_output_file,
                                 count, make_parents, positive)
from pathlib import Path

from cartpole.cosim import paths
from cartpole.cosim.describe import check_fmu

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``bench`` subcommand and its options."""
    p = sub.add_parser("bench", help="cost per step: in-process, our master, simulate_ssp, "
                       "libcosim; peak memory of a long run", **fmt)
    p.add_argument("--stop-time", type=positive, default=10.0, metavar="S",
                   help="horizon of one run [s]")
    p.add_argument("--repeat", type=count, default=7, metavar="N",
                   help="interleaved runs per row (median; the issue asks for at least 7)")
    p.add_argument("--rss-stop-time", type=positive, default=600.0, metavar="S",
                   help="horizon of the peak-memory run [s]")
    p.add_argument("--json", metavar="FILE", help="also write the figures to this JSON file (default: none)")
    p.add_argument("--native-plant-fmu", metavar="FMU",
                   help="the native (C) plant FMU measured beside --plant-fmu, the same "
                        "figures in the same run (default: with --plants-only "
                        f"{paths.default_help('native_plant')}; else none)")
    p.add_argument("--plants-only", action="store_true",
                   help="measure only the two plants side by side (step, 10 s run, study "
                        "throughput), not the four engines")
    p.add_argument("--study-runs", type=count, default=20, metavar="N",
                   help="runs of the throughput study, per plant and pass")
    p.add_argument("--workers", type=count, default=2, metavar="N",
                   help="LocalCluster workers of the throughput study")
    p.add_argument("--page", metavar="FILE", help="also write them as a Markdown results page "
                   "naming the command and the machine, e.g. docs/results/bench.md (default: "
                   "none)")
    add_fmu_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Check that every engine can run, then measure (:func:`cartpole.studies.bench.main`)."""
    import importlib.util

    from cartpole.studies.bench import main as bench_main
    from cartpole.cosim.case import Case

    check_fmus(args)
    if args.plants_only and args.native_plant_fmu is None:
        args.native_plant_fmu = paths.NATIVE_PLANT_FMU
    if args.native_plant_fmu is not None:
        if not Path(args.native_plant_fmu).is_file():
            raise UsageError(f"--native-plant-fmu: {args.native_plant_fmu!r} is not there: "
                             "build it with `python build.py` (it needs a C compiler)")
        check_fmu(args.native_plant_fmu, "native_plant")
    if args.page:
        make_parents(check_output_file(args.page, "--page"))
    ssp = paths.beside(args.controller_fmu, "ssp")
    if not ssp.is_file():
        raise UsageError(f"--controller-fmu: bench runs {str(ssp)!r} beside it, which is not "
                         "there: build it with `python build.py`")
    if args.plants_only:
        Case(stop_time=args.stop_time)
        return bench_main(args)
    if importlib.util.find_spec("libcosimpy") is None:
        raise UsageError("bench runs libcosim, which is not installed: "
                         "pip install -e '.[engines]'")
    Case(stop_time=args.stop_time)
    Case(stop_time=args.rss_stop_time)
    for option, path in (("--json", args.json), ("--page", args.page)):
        if path:
            make_parents(check_output_file(path, option))
    return bench_main(args)
