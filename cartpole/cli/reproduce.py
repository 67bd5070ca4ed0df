"""``cartpole reproduce``: the paper's simulation study through the FMUs."""
from __future__ import annotations

from cartpole.cli.common import (RESULTS, UsageError, add_fmu_options, check_fmus,
                                 check_output_folder, positive, ExitStatus)

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``reproduce`` subcommand and its options."""

    p = sub.add_parser("reproduce", help="the paper's simulation study through the FMUs", **fmt)
    p.add_argument("--out", default=str(RESULTS), metavar="DIR", help="output folder")
    p.add_argument("--stop-time", type=positive, default=10.0, metavar="S", help="horizon [s]")
    add_fmu_options(p)
    p.set_defaults(func=run)



def run(args) -> int:
    """Run the study into ``--out``; every argument is checked before the first run."""
    from cartpole.cosim.case import Case
    from cartpole.studies.chattering import SAMPLE_PERIODS
    from cartpole.studies.reproduce import PAGE, reproduce

    out = check_output_folder(args.out)
    check_fmus(args)
    slowest = max(SAMPLE_PERIODS)
    if args.stop_time < 2 * slowest:     # the rig run needs two samples for its spectrum
        raise UsageError(f"--stop-time {args.stop_time:g} is not allowed: the study's slowest "
                         f"sample period is {slowest:g} s and it needs two samples: give >= "
                         f"{2 * slowest:g}")
    for Ts in SAMPLE_PERIODS:            # refused now, not after the first runs are written
        Case(stop_time=args.stop_time, step=Ts)
    report = reproduce(out, args.stop_time, args.controller_fmu, args.plant_fmu)
    print(f"wrote {report.parent}/indices.csv, figures, {report} and its summary page "
          f"{report.parent / PAGE} (docs/results/{PAGE} is the default run's)")
    return ExitStatus.OK
