"""``cartpole hil-bench``: the HIL loop's real-time figures beside a bare paced loop."""
from __future__ import annotations

from cartpole.cli.common import whole, add_fmu_options, check_fmu, check_output_file, make_parents, positive

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``hil-bench`` subcommand and its options."""
    from cartpole.hil.rig import PRIORITIES

    p = sub.add_parser("hil-bench", help="real-time figures: a bare paced loop beside the HIL "
                       "loop against a rig-emulator process; or the cost of the log's figures",
                       **fmt)
    p.add_argument("--stop-time", type=positive, default=60.0, metavar="S",
                   help="how long each loop runs [s]")
    p.add_argument("--rate", type=positive, default=1000.0, metavar="HZ", help="loop rate [Hz]")
    p.add_argument("--priority", choices=PRIORITIES, default="realtime",
                   help="of both loops and the emulator")
    p.add_argument("--plots", action="store_true",
                   help="time the figures of a --stop-time swing-up log instead")
    p.add_argument("--live", action="store_true",
                   help="measure the live view's cost instead: a --stop-time sim-rig catch "
                   "with its page closed, then open in headless Chromium")
    p.add_argument("--tabs", type=whole, default=1, metavar="N",
                   help="with --live: the page open in N tabs (default %(default)s)")
    p.add_argument("--page", metavar="FILE", help="the real-time page instead, written to "
                   "FILE (e.g. docs/results/realtime.md): for each --hogs count, the bare loop, "
                   "a catch and a swing-up over UDP and a swing-up on the sim rig, each "
                   "--stop-time s on the real clock; with --live, the live view's cost as a "
                   "page (e.g. docs/results/live_view_cost.md) (default: none)")
    p.add_argument("--hogs", type=_hog_counts, default="0,2", metavar="N[,N...]",
                   help="with --page: the counts of CPU-bound processes to run it beside "
                   "(default %(default)s)")
    add_fmu_options(p, plant=False)
    p.add_argument("--json", metavar="FILE", help="also write the figures to this JSON file "
                   "(default: none)")
    p.set_defaults(func=run)


def _hog_counts(text: str) -> tuple:
    """``N[,N...]``: counts of CPU-bound processes, each 0 to 8."""
    import argparse

    try:
        counts = tuple(int(part) for part in text.split(","))
    except ValueError:
        counts = ()
    if not counts or any(not 0 <= n <= 8 for n in counts):
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: give counts 0 to 8, "
                                         "comma-separated, e.g. 0,2")
    return counts


def run(args) -> int:
    """Measure (:func:`cartpole.studies.hil_bench.report`)."""
    from cartpole.studies.hil_bench import report

    check_fmu(args.controller_fmu, "controller")
    for option in ("json", "page"):
        if getattr(args, option):
            make_parents(check_output_file(getattr(args, option), f"--{option}"))
    if args.page and args.plots:
        from cartpole.cli.common import UsageError
        raise UsageError("--page is not allowed with --plots: it writes the real-time page, "
                         "or with --live the live view's")
    if not 1 <= args.tabs <= 10:
        from cartpole.cli.common import UsageError
        raise UsageError(f"--tabs {args.tabs} is not allowed: 1 to 10")
    return report(args.stop_time, args.rate, args.priority, args.plots, args.controller_fmu,
                  args.json, live=args.live, tabs=args.tabs, page=args.page,
                  hog_counts=args.hogs,
                  command=f"cartpole hil-bench --page FILE --stop-time {args.stop_time:g} "
                  f"--rate {args.rate:g} --priority {args.priority} "
                  + (f"--live --tabs {args.tabs}" if args.live else
                     "--hogs " + ",".join(map(str, args.hogs))))
