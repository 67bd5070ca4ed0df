"""``cartpole describe``: an FMU's variables as a Markdown table."""
from __future__ import annotations

from cartpole.cli.common import ExitStatus, UsageError

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``describe`` subcommand and its argument."""
    p = sub.add_parser("describe", help="print an FMU's variables as a Markdown table", **fmt)
    p.add_argument("fmu", nargs="+", help="path of the .fmu file (several: a table each)")
    p.add_argument("--update-readme", metavar="FILE", default=None,
                   help="instead, replace the table under each heading \"### `NAME.fmu`\" of "
                   "this Markdown file by the FMU's own (default: print)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Print the table of each FMU, or write them into ``--update-readme``."""
    from cartpole.cosim.describe import update_readme, variable_table

    if args.update_readme:
        try:
            update_readme(args.update_readme, args.fmu)
        except ValueError as exc:        # str.index: no such heading
            raise UsageError(f"--update-readme {args.update_readme!r} has no heading for one "
                             f"of the FMUs ({exc})") from None
        return ExitStatus.OK
    print("\n\n".join(variable_table(f) for f in args.fmu))
    return ExitStatus.OK
