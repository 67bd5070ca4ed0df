"""``cartpole bench``: cost per step in four engines and the peak memory of a long run."""
from __future__ import annotations

from cartpole.cli.common import (UsageError, add_fmu_options, check_fmus, check_output_file,
                                 count, make_parents, positive)
from cartpole.cosim import paths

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
    add_fmu_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Check that every engine can run, then measure (:func:`cartpole.studies.bench.main`)."""
    import importlib.util

    from cartpole.studies.bench import main as bench_main
    from cartpole.cosim.case import Case

    check_fmus(args)
    ssp = paths.beside(args.controller_fmu, "ssp")
    if not ssp.is_file():
        raise UsageError(f"--controller-fmu: bench runs {str(ssp)!r} beside it, which is not "
                         "there: build it with `python build.py`")
    if importlib.util.find_spec("libcosimpy") is None:
        raise UsageError("bench runs libcosim, which is not installed: "
                         "pip install -e '.[engines]'")
    Case(stop_time=args.stop_time)
    Case(stop_time=args.rss_stop_time)
    if args.json:
        make_parents(check_output_file(args.json, "--json"))
    return bench_main(args)
