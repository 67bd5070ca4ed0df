"""The `cartpole` command: one module per subcommand (``cartpole/cli/<name>.py``, each
with ``add_parser`` and ``run``), the shared argument types and checks in
:mod:`cartpole.cli.common`.

Rules every subcommand keeps:

- the same flag for the same thing: ``--controller-fmu``, ``--plant-fmu``, ``--method``
  (a name or its FMU code), ``--out`` for outputs, ``--stop-time`` for horizons;
- every help line states its default; default outputs go under ``results/``;
- every argument is checked before anything is created; an output's parent folders
  are created only once the run is about to start, so a refused run writes nothing;
- a user's mistake ends with exit status 2 and one line on stderr naming the bad value,
  never a traceback.
"""
from __future__ import annotations

import sys

from cartpole.cli import (bench, describe, estimation, fmus, hil, hil_bench, limit_cycle,
                          reproduce, rig_check, rig_emulator, rig_study, rig_tune, simulate,
                          sweep, view)
from cartpole.cli.common import (INTERRUPTED_STATUS, STARTUP_STATUS, USAGE_STATUS, ExitStatus,
                                 HelpFormatter, Parser, UsageError, check_fmu,
                                 check_output_file, check_output_folder,
                                 discretization_argument, make_parents, method_argument,
                                 one_line, published, scenario_argument)
from cartpole.cli.simulate import OWN_FLAG, check_set_names, settable_parameters
from cartpole import __version__
from cartpole.errors import CartpoleError, StartupError, exit_status_table

__all__ = ["main", "build_parser", "exit_status_table", "UsageError", "method_argument", "scenario_argument",
           "discretization_argument", "check_set_names", "settable_parameters",
           "check_output_file", "check_output_folder", "check_fmu", "make_parents",
           "published", "OWN_FLAG", "SUBCOMMANDS"]

# In the order `cartpole --help` lists them.
SUBCOMMANDS = (simulate.add_parser, reproduce.add_parser, hil.add_parser,
               rig_emulator.add_parser, sweep.add_parser, describe.add_parser, fmus.add_parser,
               bench.add_parser, sweep.add_bench_parser, hil_bench.add_parser,
               rig_tune.add_parser, rig_study.add_parser, limit_cycle.add_parser,
               rig_check.add_parser, estimation.add_parser, view.add_parser)


def build_parser() -> Parser:
    """The parser of every subcommand; ``args.func(args)`` runs the one given."""
    parser = Parser(prog="cartpole", formatter_class=HelpFormatter,
                    description="Sliding-mode control of the cart pole through FMUs (Mobayen "
                    "et al., ISA Trans. 2018). Default outputs go under results/.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}",
                        help="print the version of cartpole-smc and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add_parser in SUBCOMMANDS:
        add_parser(sub, formatter_class=HelpFormatter)
    for command in sub.choices.values():   # each names itself in its errors
        command.strict = True
    return parser


def main(argv=None) -> int:
    """Run the ``cartpole`` command; returns its exit status, one of
    :class:`cartpole.errors.ExitStatus` (2: a refused argument).

    A user's mistake (a refused argument, a missing or broken file, an FMU's refusal of a
    parameter, a run that faults) prints one line on stderr; it never shows a traceback.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:            # --help (0) or a usage error (2), already printed
        return ExitStatus.OK if exc.code in (0, None) else USAGE_STATUS
    prog = f"cartpole {args.command}"
    try:
        return args.func(args)
    except KeyboardInterrupt as exc:
        why = f" ({one_line(exc)})" if str(exc) else ""
        print(f"{prog}: interrupted{why}", file=sys.stderr)
        return INTERRUPTED_STATUS
    except StartupError as exc:          # before the usage errors: it is a RuntimeError too
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
        return STARTUP_STATUS
    except (CartpoleError, ValueError, OSError, RuntimeError) as exc:
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
        return USAGE_STATUS

