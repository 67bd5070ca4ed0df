"""The live view's server process: ``python -m cartpole.hil.live.serve``.

Started by :class:`cartpole.hil.live.LiveView` with the server's ends of the feed's two
pipes (``pass_fds``). Its first line on stdin: ``{"info", "port", "allow_remote",
"rows_fd", "commands_fd"}``; its first line on stdout: ``{"port", "token"}``, then one
``{"counts": ...}`` line each time the loop's process asks. It ends on the loop's
``close``, or when the loop's process closes its end (it exited).
"""
from __future__ import annotations

import json
import signal
import sys

from cartpole.hil.live.server import LiveServer, PipeFeed

__all__ = ["main"]


def main() -> int:
    # Ctrl-C reaches the whole process group: the run stops on it and then closes this
    # server (or its pipe ends when the run's process exits); it never ends it first.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cfg = json.loads(sys.stdin.readline())

    def counts(c):
        print(json.dumps({"counts": c}), flush=True)

    server = LiveServer(cfg["info"], feed=PipeFeed(cfg["rows_fd"], cfg["commands_fd"]),
                        port=cfg["port"], allow_remote=cfg["allow_remote"], on_counts=counts)
    try:
        server.start()
    except Exception as exc:         # the loop's process says why and runs no page
        print(json.dumps({"error": str(exc)}), flush=True)
        return 1
    print(json.dumps({"port": server.port, "token": server.token}), flush=True)
    server.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
