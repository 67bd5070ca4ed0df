"""``cartpole rig-check``: the guided bring-up of a rig (:mod:`cartpole.hil.rigcheck`)."""
from __future__ import annotations

import argparse
import sys

from cartpole.cli.common import INCOMPLETE_STATUS, one_line

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``rig-check`` subcommand and its options."""
    from cartpole.hil.rigcheck import CheckConfig, MAX_VOLTS_SHARE

    d = CheckConfig()
    p = sub.add_parser("rig-check", help="guided bring-up before the first HIL run: encoders, "
                       "switches, e-stop, a low-voltage pulse; writes the calibration back",
                       **fmt)
    p.add_argument("--rig", default=d.rig, help="sim, sim:RIGFILE, nidaqmx:RIGFILE or "
                   "comedi:RIGFILE (default %(default)s)")
    p.add_argument("--distance", type=float, default=d.distance, metavar="M",
                   help="how far you move the cart by hand, measured [m] (default %(default)s)")
    p.add_argument("--volts", type=float, default=d.volts, metavar="V",
                   help="the pulse's output [V, before the amplifier], at most "
                   f"{MAX_VOLTS_SHARE:g} of the output's full scale (default %(default)s)")
    p.add_argument("--pulse", type=float, default=d.pulse_s, metavar="S",
                   help="the pulse's length [s] (default %(default)s)")
    write = p.add_mutually_exclusive_group()
    write.add_argument("--write", action="store_true", default=None,
                       help="write the calibration into the rig file without asking "
                       "(default: ask)")
    write.add_argument("--no-write", dest="write", action="store_false", default=None,
                       help="never write the rig file (default: ask)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the check at the terminal; status 3 when a step stopped it."""
    from cartpole.hil.rig import check_rig
    from cartpole.hil.rigcheck import CheckConfig, CheckFailed, StdinOperator, rig_check

    cfg = CheckConfig(rig=args.rig, distance=args.distance, volts=args.volts,
                      pulse_s=args.pulse, write=args.write)
    check_rig(cfg.rig)
    try:
        report = rig_check(cfg, StdinOperator())
    except CheckFailed as exc:
        print(f"cartpole rig-check: stopped: {one_line(exc)} (output zero, amplifier off)",
              file=sys.stderr)
        return INCOMPLETE_STATUS
    print(f"cartpole rig-check: passed; {'written' if report['written'] else 'not written'}",
          file=sys.stderr)
    return 0
