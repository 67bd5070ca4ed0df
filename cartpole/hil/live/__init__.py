"""The bench's live view: watch, stop and tune a HIL run from a browser while it runs.

``cartpole hil --live`` serves one page on loopback (:class:`LiveView`): the pole's
angle, the cart's position, the force asked and applied, the mode, the loop's
lateness and overruns, the safety bounds as lines; a DISARM button; the
controller FMU's tunable gains. ``cartpole view LOG`` serves a finished run's log in
the same page (:func:`view_log`).

The loop stays the loop: it writes every n-th period to a pipe and reads commands from
another, neither ever waiting (:mod:`cartpole.hil.live.feed`); the web server runs in a
process of its own (:mod:`cartpole.hil.live.serve`, :mod:`cartpole.hil.live.server`).
"""
from __future__ import annotations

import csv
import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

from cartpole.errors import InvalidValueError
from cartpole.hil.live.feed import FEED_FIELDS, FEED_HZ, LiveFeed, decimation
from cartpole.hil.live.server import LiveServer
from cartpole.hil.live.tuning import set_gain, tunable_gains

__all__ = ["LiveView", "LiveFeed", "LiveServer", "run_info", "read_log_view", "view_log",
           "FEED_FIELDS", "FEED_HZ", "decimation", "set_gain", "tunable_gains"]


def run_info(cfg, method: str | None = None) -> dict:
    """What the page shows beside the traces of a run of ``cfg`` (a HilConfig)."""
    return {"title": f"{cfg.preset_spec.name} on {cfg.rig}, {method or cfg.preset_spec.method}"
                     f", {cfg.clock} clock, {cfg.rate:g} Hz",
            "rate": cfg.rate, "duration": cfg.duration,
            "bounds": {"x": cfg.soft_limit_x, "theta_deg": cfg.angle_limit_deg,
                       "u": cfg.rig_params.max_force},
            "tunable": {}}


class LiveView:
    """One run's live view: its feed (the loop's side) and its server, a process of its own
    (:mod:`cartpole.hil.live.serve`).

    Parameters
    ----------
    cfg : cartpole.hil.master.HilConfig
    port : int
        0: any free port (the URL says which).
    allow_remote : bool
        Serve every interface, not only loopback (the page warns; the token is needed
        as ever).
    info : dict, optional
        What the page shows of another procedure than a HIL run (``cfg`` None:
        :func:`cartpole.hil.live.bringup.bringup_info`); every row is drawn.
    """

    def __init__(self, cfg, port: int = 0, allow_remote: bool = False, info: dict | None = None):
        self.cfg = cfg
        self.feed = LiveFeed(FEED_HZ if info is not None else cfg.rate)
        self.info = info if info is not None else run_info(cfg)
        self.port = port
        self.allow_remote = bool(allow_remote)
        self.token = None
        self.url = None
        self.proc = None
        self._counts = {}

    def start(self) -> str:
        """Start the server process; the page's URL (with the run's token)."""
        rows_fd, commands_fd = self.feed.server_fds
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cartpole.hil.live.serve"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, pass_fds=(rows_fd, commands_fd), text=True)
        os.close(rows_fd)
        os.close(commands_fd)
        self.proc.stdin.write(json.dumps({
            "info": self.info, "port": self.port, "allow_remote": self.allow_remote,
            "rows_fd": rows_fd, "commands_fd": commands_fd}) + "\n")
        self.proc.stdin.close()
        got = self._reply(30.0)
        if "port" not in got:
            self.close(0.0)
            raise InvalidValueError(f"the live view cannot serve on port {self.port}: "
                                    f"{got.get('error', 'its server did not start')}")
        self.port, self.token = got["port"], got["token"]
        host = "HOST" if self.allow_remote else "127.0.0.1"
        self.url = f"http://{host}:{self.port}/?token={self.token}"
        return self.url

    def _reply(self, timeout: float) -> dict:
        """The server's next line on its stdout, or {} after ``timeout`` [s]."""
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        line = self.proc.stdout.readline() if ready else ""
        try:
            return json.loads(line) if line else {}
        except ValueError:
            return {}

    def attach(self, ctrl, log, clock, method: str) -> None:
        """The run's controller FMU is initialized: tunes go to it, and are lines of ``log``."""
        gains = tunable_gains(ctrl, method)
        self.feed.attach(ctrl, log, gains)
        self.info["tunable"] = gains
        self.info["title"] = run_info(self.cfg, method)["title"]
        self.feed.write({"e": {"type": "gains", "tunable": gains, "title": self.info["title"]}})

    def requests(self) -> dict:
        """The server's counts of requests served and refused (not from the loop: it asks
        its server process and waits up to 5 s for the answer)."""
        if self.proc is not None and self.proc.poll() is None:
            self.feed.write({"counts": True}, wait=True)
            self._counts = self._reply(5.0).get("counts", self._counts)
        return dict(self._counts)

    def summary(self) -> dict:
        """The summary's ``live``: tunes, refusals, DISARM, requests served and refused."""
        return {**self.feed.summary(), "requests": self.requests(), "port": self.port,
                "remote": self.allow_remote, "info": self.info}

    def finish(self, summary: dict) -> None:
        """The run ended: the page freezes on the whole run and shows why it stopped."""
        live = summary.get("live", {})
        self.feed.write({"end": {"stop_reason": summary["stop_reason"],
                                 "tunes": live.get("tunes", []),
                                 "refused": live.get("refused", [])}}, wait=True)

    def close(self, linger: float = 0.5) -> None:
        """Stop the server after ``linger`` s (for the end to reach the pages)."""
        if self.proc is None:
            return
        time.sleep(max(0.0, linger))
        self.feed.write({"close": True}, wait=True)
        self.feed.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()


def read_log_view(path) -> tuple[list, dict]:
    """A finished run's log as the page's rows (every :func:`decimation` th period) and
    its end (``stop_reason``, ``tunes``, ``refused``); ``overruns`` counts the periods the
    loop skipped (gaps in ``k``: an overrun re-aligns it to the next deadline ahead)."""
    rows, tunes, refused = [], [], []
    stop = "no stop line: the run was cut off"
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or header[:2] != ["k", "t"]:
            raise InvalidValueError(f"log={str(path)!r} is not allowed: it is not a HIL log "
                                    "(its first line is not the header k,t,...)")
        at = {name: i for i, name in enumerate(header)}
        need = [at[n] for n in ("k", "t", "theta", "x", "u", "u_applied", "mode",
                                "lateness_us")]
        ik, it, ith, ix, iu, ia, im, il = need
        parsed, last_k, skipped = [], None, 0
        for row in reader:
            if not row:
                continue
            if row[0] == "#":
                kind = row[1] if len(row) > 1 else ""
                if kind.startswith("stop: "):
                    stop = kind[len("stop: "):]
                elif kind in ("tune", "tune refused") and len(row) >= 7:
                    entry = {"k": int(row[2]), "t": float(row[3]), "name": row[4],
                             "old": float(row[5])}
                    if kind == "tune":
                        tunes.append({**entry, "new": float(row[6])})
                    else:
                        refused.append({**entry, "requested": float(row[6]),
                                        "message": row[7] if len(row) > 7 else ""})
                continue
            if len(row) != len(header):
                continue                     # a torn last line
            k = int(row[ik])
            if last_k is not None and k > last_k + 1:
                skipped += k - last_k - 1
            last_k = k
            parsed.append((k, float(row[it]), float(row[ith]), float(row[ix]), float(row[iu]),
                           float(row[ia]), row[im] == "balance", float(row[il]), skipped))
    if len(parsed) > 1:
        rate = (parsed[-1][0] - parsed[0][0]) / max(parsed[-1][1] - parsed[0][1], 1e-12)
        every = decimation(rate)
        rows = [r for r in parsed if r[0] % every == 0] or parsed[:1]
    else:
        rows = parsed
    return rows, {"stop_reason": stop, "tunes": tunes, "refused": refused}


def view_log(path, port: int = 0, allow_remote: bool = False) -> LiveServer:
    """A started server of a finished run's log (:func:`read_log_view`); its summary beside
    the log (``<log>_summary.json``), when there, gives the title and the bounds."""
    from cartpole.hil.master import HilConfig, summary_beside

    rows, end = read_log_view(path)
    cfg = HilConfig(plots=False)
    span = rows[-1][1] - rows[0][1] if len(rows) > 1 else 0.0
    rate = round((rows[-1][0] - rows[0][0]) / span, 3) if span > 0 else 0.0
    info = {"title": f"{Path(path).name} (finished run)", "rate": rate, "duration": span,
            "bounds": {"x": cfg.soft_limit_x, "theta_deg": cfg.angle_limit_deg,
                       "u": cfg.rig_params.max_force}, "tunable": {}}
    beside = Path(summary_beside(path))
    if beside.is_file():
        try:
            summary = json.loads(beside.read_text())
        except ValueError:
            summary = {}
        known = (summary.get("live") or {}).get("info") or {}
        info["bounds"] = known.get("bounds", info["bounds"])
        info["title"] = f"{Path(path).name}: " + known.get("title", "{} on {}, {}".format(
            summary.get("preset"), summary.get("rig"), summary.get("method")))
        end["stop_reason"] = summary.get("stop_reason", end["stop_reason"])
    server = LiveServer(info, history=rows, end=end, port=port, allow_remote=allow_remote)
    server.start()
    return server
