"""``cartpole view LOG``: a finished HIL run's log in the live view's page; and the live
view's options of ``cartpole hil`` (``--live``, ``--live-port``, ``--allow-remote``)."""
from __future__ import annotations

import argparse
import sys
import time

from cartpole.cli.common import finite, UsageError
from cartpole.errors import ExitStatus

__all__ = ["add_parser", "run", "add_live_options", "start_live"]


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: a port number in "
                                         "[0, 65535] (0: any free port)")
    return port


def add_live_options(p) -> None:
    """``--live``, ``--live-port``, ``--allow-remote``: the same in every subcommand."""
    p.add_argument("--live", action="store_true",
                   help="serve the live view: a page on loopback (its URL, with the run's "
                   "token, is printed) that draws the run, stops it (DISARM) and tunes the "
                   "controller's tunable gains (default: off)")
    p.add_argument("--live-port", type=_port, default=0, metavar="PORT",
                   help="the live view's port (default 0: any free one)")
    p.add_argument("--allow-remote", action="store_true",
                   help="serve the page on every interface, not only loopback; anyone with "
                   "the URL can stop and tune the run (default: loopback only)")


def start_live(args, cfg, info=None):
    """The started :class:`~cartpole.hil.live.LiveView` of ``--live`` (its URL printed on
    stderr), or None; ``info``: the page's, for a procedure other than a HIL run."""
    if not args.live:
        if args.allow_remote or args.live_port:
            raise UsageError("--allow-remote and --live-port are options of --live: add --live")
        return None
    from cartpole.hil.live import LiveView

    view = LiveView(cfg, port=args.live_port, allow_remote=args.allow_remote, info=info)
    url = view.start()
    print(f"live view: {url}" + (" (served to the network: HOST is this machine's name; "
                                 "keep the token secret)" if args.allow_remote else ""),
          file=sys.stderr, flush=True)
    return view


def add_parser(sub, **fmt) -> None:
    """The ``view`` subcommand and its options."""
    p = sub.add_parser("view", help="a finished HIL run's log in the live view's page", **fmt)
    p.add_argument("log", metavar="LOG", help="the run's log (cartpole hil --log)")
    p.add_argument("--live-port", type=_port, default=0, metavar="PORT",
                   help="the page's port (default 0: any free one)")
    p.add_argument("--allow-remote", action="store_true",
                   help="serve the page on every interface, not only loopback "
                   "(default: loopback only)")
    p.add_argument("--for", dest="serve_s", type=finite, default=None, metavar="S",
                   help="stop serving after S seconds (default: until Ctrl-C)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Serve the log's page until Ctrl-C (or ``--for`` seconds)."""
    from pathlib import Path

    from cartpole.hil.live import view_log

    log = Path(args.log)
    if not log.is_file():
        what = ("a folder" if log.is_dir() else "not a regular file" if log.exists()
                else "no such file")
        hint = f" (e.g. {log / 'hil.csv'})" if log.is_dir() else ""
        raise UsageError(f"LOG={args.log!r} is not allowed: {what}; give the log file of "
                         f"cartpole hil{hint}")
    if args.serve_s is not None and not args.serve_s > 0:
        raise UsageError(f"--for {args.serve_s!r} is not allowed: a time > 0 [s]")
    server = view_log(args.log, port=args.live_port, allow_remote=args.allow_remote)
    print(f"view: {server.url}", file=sys.stderr, flush=True)
    try:
        time.sleep(args.serve_s if args.serve_s is not None else 10 ** 9)
    except KeyboardInterrupt:
        pass
    finally:
        server.close(0.0)
    counts = server.counts()
    print(f"view: served {counts['pages']} page(s); refused {counts['refused_token']} "
          "request(s) without the token", file=sys.stderr)
    return ExitStatus.OK
