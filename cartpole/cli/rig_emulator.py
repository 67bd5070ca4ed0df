"""``cartpole rig-emulator``: the rig physics behind a UDP DAQ node, in real time."""
from __future__ import annotations

import sys

from cartpole.cli.common import (finite, count, non_negative, port_number, positive,
                                 ExitStatus, UsageError)

__all__ = ["add_parser", "run"]


def add_parser(sub, **fmt) -> None:
    """The ``rig-emulator`` subcommand and its options."""
    from cartpole.hil.protocol import DEFAULT_KEY_FILE
    from cartpole.hil.rig import PRIORITIES

    p = sub.add_parser("rig-emulator", help="the rig physics behind a UDP DAQ node, real time; "
                       "serves one master after another", **fmt)
    p.add_argument("--port", type=port_number, default=9000,
                   help="UDP port, 0: any free one (default %(default)s)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default %(default)s)")
    p.add_argument("--rig-file", metavar="RIGFILE",
                   help="the rig the node emulates: its encoders, output, motor, track, pole "
                   "and friction (give the master the same file: cartpole hil --rig-file) "
                   "(default: the calibrated IP02, examples/rigs/ip02_sim.toml)")
    p.add_argument("--place-deg", type=finite, metavar="DEG",
                   help="the operator holds the pole this far from upright after homing and "
                        "lets go at arming, a catch (default: it stays hanging)")
    p.add_argument("--duration", type=positive, metavar="S",
                   help="stop after this many seconds (default: run until Ctrl-C)")
    for name, help_ in (("silent-after", "stop answering S s after a session's first read "
                         "(default: never)"),
                        ("corrupt-after", "corrupt every reply after S s (default: never)"),
                        ("delay-after", "delay every reply after S s (default: never)"),
                        ("delay-ms", "the delay of --delay-after [ms] (default 5)"),
                        ("duplicate-every", "send every N-th reply twice (default: never)"),
                        ("glitch-at", "make the pole counter jump at S s (default: never)"),
                        ("estop-at", "press the emergency stop at S s (default: never)")):
        p.add_argument(f"--{name}", type=count if name == "duplicate-every" else non_negative,
                       help=help_, metavar={
            "delay-ms": "MS", "duplicate-every": "N"}.get(name, "S"))
    p.add_argument("--priority", choices=PRIORITIES, default="realtime",
                   help="realtime: serve under SCHED_FIFO when the system permits it "
                   "(default %(default)s)")
    p.add_argument("--key-file", metavar="PATH",
                   help="the key shared with the master, hex digits, mode 0600; on loopback "
                   f"it is created when absent (default {DEFAULT_KEY_FILE}; beyond loopback "
                   "required, an existing file)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a --host that is not a loopback address (default: loopback "
                   "only)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Check every option (before the key file may be created), then serve."""
    from cartpole.hil import protocol as P
    from cartpole.hil.node import RigNode, check_node_options
    from cartpole.hil.rigfile import load_rig_file
    from cartpole.signals import deferred_signals
    from plant.rig import RigParams

    faults = {k: v for k, v in (("silent_after", args.silent_after),
                                ("corrupt_after", args.corrupt_after),
                                ("delay_after", args.delay_after), ("delay_ms", args.delay_ms),
                                ("duplicate_every", args.duplicate_every),
                                ("glitch_at", args.glitch_at), ("estop_at", args.estop_at))
              if v is not None}
    # Every option is checked before the key file may be created.
    check_node_options(args.port, args.place_deg, faults, args.duration)
    params = RigParams() if args.rig_file is None else load_rig_file(args.rig_file).params
    if args.key_file == "":
        raise UsageError("--key-file '' is not allowed: give a file name")
    remote = not P.is_loopback(args.host)
    if remote and not args.allow_remote:
        raise UsageError(f"--host {args.host!r} is not allowed without --allow-remote: it is "
                         "not a loopback address, and anyone who can reach it could try to talk "
                         "to the node; add --allow-remote and --key-file PATH of an existing key")
    if remote and args.key_file is None:
        raise UsageError(f"--host {args.host!r} with --allow-remote needs --key-file PATH: an "
                         "existing key file (mode 0600) shared with the master; beyond loopback "
                         "no key is created")
    key_file = args.key_file or str(P.DEFAULT_KEY_FILE)
    if not remote and P.create_key(key_file):
        print(f"rig-emulator: created the key file {key_file} ({P.NEW_KEY_BYTES} random bytes "
              "as hex, mode 0600); cartpole hil --key-file reads it, by default there",
              file=sys.stderr, flush=True)
    key = P.load_key(key_file, missing=(
        "create one, e.g. (umask 077; python3 -c 'import secrets; "
        f"print(secrets.token_hex(32))' > {key_file}), and give the master a copy"))
    node = RigNode(args.host, args.port, params=params, place_deg=args.place_deg, faults=faults,
                   duration=args.duration, priority=args.priority, key=key,
                   allow_remote=args.allow_remote)
    if remote:
        print(f"rig-emulator: warning: listening on udp://{args.host}:{node.port}, beyond "
              "loopback: anyone who can reach that address can try to talk to the node (it "
              f"obeys only datagrams authenticated with the key in {key_file}); keep it on a "
              "lab-only interface behind a firewall", file=sys.stderr, flush=True)
    # SIGTERM and Ctrl-C end it, saying which; caught from before it says it listens.
    with deferred_signals() as signalled:
        print(f"rig-emulator listening on udp://{args.host}:{node.port}", flush=True)
        node.serve(args.duration, signalled=signalled)
    return ExitStatus.OK

