"""``cartpole estimation``: how well each velocity estimator serves the laws (the table of
:mod:`cartpole.studies.estimation`), or with ``--hil`` what each does in the closed loop."""
from __future__ import annotations

import math
import sys

from cartpole.cli.common import (whole, ExitStatus, UsageError, add_fmu_options, check_fmu,
                                 check_output_file, make_parents, positive)

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``estimation`` subcommand and its options."""
    p = sub.add_parser("estimation", help="the velocity estimators' study on the sim rig's "
                       "physics (noise on S1 and lag), or with --hil their closed-loop runs",
                       **fmt)
    p.add_argument("--stop-time", type=positive, default=None, metavar="S",
                   help="length of each rate's trajectory [s] (default: 10; not with --hil, "
                   "whose runs are the presets' 30 s catch and 60 s swing-up)")
    p.add_argument("--seed", type=whole, default=None, metavar="N",
                   help="seed of the sampling jitter (default: 0; not with --hil)")
    p.add_argument("--hil", action="store_true", help="the closed-loop table instead: HIL "
                   "runs of LQR and ASTDTSMC with each estimator (virtual clock)")
    p.add_argument("--page", metavar="FILE", help="also write the table as a Markdown results "
                   "page naming the command and the machine, e.g. docs/results/estimation.md "
                   "(default: none)")
    add_fmu_options(p, plant=False)
    p.set_defaults(func=run)


def run(args) -> int:
    """Print :func:`cartpole.studies.estimation.table` of a fresh study, or with ``--hil``
    :func:`~cartpole.studies.estimation.hil_table`; with ``--page`` also as a results page
    (:func:`~cartpole.studies.estimation.page`)."""
    from cartpole.studies import estimation

    if args.page:
        make_parents(check_output_file(args.page, "--page"))
    if args.hil:
        given = [o for o, v in (("--stop-time", args.stop_time), ("--seed", args.seed))
                 if v is not None]
        if given:
            raise UsageError(f"{' and '.join(given)} is not allowed with --hil: its runs are "
                             "the presets' 30 s catch and 60 s swing-up on the sim rig's own "
                             "seed")
        check_fmu(args.controller_fmu, "controller")
        text = estimation.hil_table(estimation.hil_rows(args.controller_fmu))
        command = "cartpole estimation --hil"
    else:
        args.stop_time = 10.0 if args.stop_time is None else args.stop_time
        args.seed = 0 if args.seed is None else args.seed
        shortest = estimation.SKIP_S + estimation.MAX_LAG_S
        if not (math.isfinite(args.stop_time) and args.stop_time > shortest):
            raise UsageError(f"--stop-time {args.stop_time!r} is not allowed: it must be > "
                             f"{shortest:g} s (the first {estimation.SKIP_S:g} s is skipped, "
                             f"lags up to {estimation.MAX_LAG_S * 1e3:g} ms are fitted)")
        text = estimation.table(estimation.study(stop_time=args.stop_time, seed=args.seed))
        command = f"cartpole estimation --stop-time {args.stop_time:g} --seed {args.seed}"
    print(text)
    if args.page:
        from cartpole.results.outputs import write_text

        write_text(args.page, estimation.page(text, command, args.page, args.hil), "--page")
        print(f"estimation: wrote {args.page}", file=sys.stderr)
    return ExitStatus.OK
