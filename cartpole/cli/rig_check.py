"""``cartpole rig-check``: the guided bring-up of a rig (:mod:`cartpole.hil.rigcheck`)."""
from __future__ import annotations

import argparse
import sys

from cartpole.cli.common import positive, INCOMPLETE_STATUS, ExitStatus, add_key_file_option, one_line
from cartpole.cli.view import add_live_options, start_live

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``rig-check`` subcommand and its options."""
    from cartpole.hil.rigcheck import CheckConfig, MAX_VOLTS_SHARE

    d = CheckConfig()
    p = sub.add_parser("rig-check", help="guided bring-up before the first HIL run: encoders, "
                       "switches, e-stop, a low-voltage pulse; writes the calibration back",
                       **fmt)
    p.add_argument("--rig", default=d.rig, help="sim, sim:RIGFILE, nidaqmx:RIGFILE, "
                   "comedi:RIGFILE or udp://HOST:PORT (a DAQ node) (default %(default)s)")
    p.add_argument("--distance", type=positive, default=d.distance, metavar="M",
                   help="how far you move the cart by hand, measured [m] (default %(default)s)")
    p.add_argument("--volts", type=positive, default=d.volts, metavar="V",
                   help="the pulse's output [V, before the amplifier], at most "
                   f"{MAX_VOLTS_SHARE:g} of the output's full scale (default %(default)s)")
    p.add_argument("--pulse", type=positive, default=d.pulse_s, metavar="S",
                   help="the pulse's length [s] (default %(default)s)")
    write = p.add_mutually_exclusive_group()
    write.add_argument("--write", action="store_true", default=None,
                       help="write the calibration into the rig file without asking "
                       "(default: ask)")
    write.add_argument("--no-write", dest="write", action="store_false", default=None,
                       help="never write the rig file (default: ask)")
    add_key_file_option(p)
    add_live_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the check at the terminal; status 3 when a step stopped it."""
    from cartpole.hil.rig import check_rig
    from cartpole.hil.rigcheck import CheckConfig, CheckFailed, StdinOperator, rig_check

    cfg = CheckConfig(rig=args.rig, distance=args.distance, volts=args.volts,
                      pulse_s=args.pulse, write=args.write, key_file=args.key_file)
    check_rig(cfg.rig)
    live = start_live(args, None, _bringup_info(cfg)) if args.live else start_live(args, None)
    end = "the check did not finish"
    try:
        report = rig_check(cfg, StdinOperator(), live=live)
        end = "passed"
    except CheckFailed as exc:
        end = f"stopped: {one_line(exc)} (output zero, amplifier off)"
        print(f"cartpole rig-check: {end}", file=sys.stderr)
        return INCOMPLETE_STATUS
    finally:
        if live is not None:
            live.finish({"stop_reason": end})
            live.close()
    print(f"cartpole rig-check: passed; {'written' if report['written'] else 'not written'}",
          file=sys.stderr)
    return ExitStatus.OK


def _bringup_info(cfg) -> dict:
    from cartpole.hil.live.bringup import bringup_info
    from cartpole.hil.rigfile import load_rig_file
    from plant.rig import RigParams

    return bringup_info(cfg.rig, load_rig_file(cfg.rig_file).params if cfg.rig_file
                        else RigParams())
