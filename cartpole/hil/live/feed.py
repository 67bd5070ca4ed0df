"""The loop's side of the live view: a decimated copy of its log stream out, commands in.

The web server runs in a process of its own (:mod:`cartpole.hil.live.serve`): no
thread of the loop's process runs its Python, so no server work holds the GIL
the loop needs (a thread that held it while the host ran something else would
stall the loop for as long). Between the two, two pipes whose loop ends are
non-blocking: every n-th period the loop writes one line (``os.write`` of a few
hundred bytes; a full pipe, a server that fell behind, drops the line and counts
it), and at the start of every period it reads the commands pipe (``os.read``,
which returns at once, empty nearly always). Nothing the page does can make
either wait.
"""
from __future__ import annotations

import collections
import json
import os
import time
from dataclasses import asdict, dataclass

from cartpole.hil.loop import SafeStop

__all__ = ["FEED_FIELDS", "FEED_HZ", "LiveFeed", "Disarm", "Tune", "decimation",
           "command_from", "MAX_LINE"]

# What the page draws, one row per decimated period.
FEED_FIELDS = ("k", "t", "theta", "x", "u", "u_applied", "balance", "lateness_us",
               "overruns")
FEED_HZ = 50.0                # rows a second the page gets (the loop's rate at most)
MAX_LINE = 4096               # a line on a pipe: written whole (PIPE_BUF) or not at all


def decimation(rate: float) -> int:
    """Every how many periods a row goes to the page: :data:`FEED_HZ` of ``rate``."""
    return max(1, int(round(rate / FEED_HZ)))


@dataclass(frozen=True)
class Disarm:
    """The operator's DISARM; ``received``: ``time.perf_counter()`` (CLOCK_MONOTONIC, the
    same in every process) when the server got it."""

    received: float
    client: str = ""


@dataclass(frozen=True)
class Tune:
    """Set the controller FMU's tunable gain ``name`` to ``value`` between two steps."""

    name: str
    value: float
    received: float
    client: str = ""


def command_from(line: bytes):
    """The :class:`Disarm` or :class:`Tune` of one line of the commands pipe, or None."""
    try:
        d = json.loads(line)
        if d.pop("type") == "disarm":
            return Disarm(float(d["received"]), str(d.get("client", "")))
        return Tune(str(d["name"]), float(d["value"]), float(d["received"]),
                    str(d.get("client", "")))
    except (ValueError, KeyError, TypeError, AttributeError):
        return None


def command_line(cmd) -> bytes:
    """One line of the commands pipe."""
    kind = "disarm" if isinstance(cmd, Disarm) else "tune"
    return json.dumps({"type": kind, **asdict(cmd)}).encode() + b"\n"


class LiveFeed:
    """The loop's hooks: :meth:`period` after each logged period, :meth:`between_steps` at
    the start of each. It makes the two pipes; :attr:`server_fds` are the server's ends
    (rows to read, commands to write).

    Parameters
    ----------
    rate : float
        The loop's rate [Hz]; every :func:`decimation` th period is copied.

    Attributes
    ----------
    tunable : dict
        ``{name: (value, min, max, unit)}`` of the controller FMU's tunable gains as they
        run (:func:`cartpole.hil.live.tuning.tunable_gains`).
    tunes : list of dict
        Every change applied: ``k``, ``t`` [s, the log's ``t``], ``name``, ``old``, ``new``.
    refused : list of dict
        Every change the FMU refused: the same with ``requested`` and ``message``.
    dropped : int
        Lines dropped because the server fell behind (its pipe was full).
    """

    def __init__(self, rate: float):
        self.every = decimation(rate)
        self.tunable = {}
        self.tunes, self.refused = [], []
        self.dropped = 0
        self.ctrl = self.log = None
        self.disarm = None            # (Disarm, k, lag [s]) once obeyed
        self._injected = collections.deque()     # commands given in this process (tests)
        self._pending = b""
        rows_r, self._rows_w = os.pipe()
        self._cmds_r, cmds_w = os.pipe()
        os.set_blocking(self._rows_w, False)
        os.set_blocking(self._cmds_r, False)
        self.server_fds = (rows_r, cmds_w)

    def close(self) -> None:
        """Close the loop's ends (the server sees the end of its rows)."""
        for fd in (self._rows_w, self._cmds_r):
            try:
                os.close(fd)
            except OSError:
                pass

    # ---- the loop's side -----------------------------------------------------------
    def attach(self, ctrl, log, tunable: dict) -> None:
        """The run's controller FMU (tunes go to it) and log (tunes are lines of it)."""
        self.ctrl, self.log, self.tunable = ctrl, log, dict(tunable)

    def write(self, message: dict, wait: bool = False) -> bool:
        """One line to the server; False (counted) when it did not fit. Never waits in the
        loop; ``wait`` (after the run: the end, a line of any length) waits up to 5 s."""
        line = json.dumps(message).encode() + b"\n"
        if not wait:
            if len(line) > MAX_LINE:
                return False
            try:
                os.write(self._rows_w, line)
                return True
            except (BlockingIOError, OSError):
                self.dropped += 1
                return False
        until = time.monotonic() + 5.0
        while line and time.monotonic() < until:
            try:
                line = line[os.write(self._rows_w, line):]
            except BlockingIOError:
                time.sleep(0.01)
            except OSError:
                return False
        return not line

    def period(self, k, t, theta, x, u, applied, balance, lateness, overruns) -> None:
        """Period ``k`` was logged: every :attr:`every` th goes to the page."""
        if k % self.every:
            return
        line = (f'{{"r":[{k},{t!r},{theta!r},{x!r},{u!r},{applied!r},'
                f'{"true" if balance else "false"},{lateness * 1e6:.1f},{overruns}]}}\n')
        try:
            os.write(self._rows_w, line.encode())
        except (BlockingIOError, BrokenPipeError, OSError):
            self.dropped += 1

    def inject(self, cmd) -> None:
        """A command given in this process (tests): obeyed as one from the page."""
        self._injected.append(cmd)

    def _next_command(self):
        if self._injected:
            return self._injected.popleft()
        if b"\n" not in self._pending:
            try:
                chunk = os.read(self._cmds_r, MAX_LINE)
            except (BlockingIOError, OSError):
                return None
            if not chunk:
                return None
            self._pending += chunk
        line, sep, rest = self._pending.partition(b"\n")
        if not sep:
            return None
        self._pending = rest
        return command_from(line)

    def between_steps(self, k: int, t: float) -> None:
        """Period ``k`` (its deadline ``t``, the log's ``t``) starts: obey one command.

        A DISARM raises :class:`~cartpole.hil.loop.SafeStop` (the run zeroes the output,
        then disarms); a tune sets the gain through FMI now, before this period's step.
        """
        cmd = self._next_command()
        if cmd is None:
            return
        if isinstance(cmd, Disarm):
            lag = max(0.0, time.perf_counter() - cmd.received)
            self.disarm = (cmd, k, lag)
            # no comma: the log's last line stays one plain CSV field
            raise SafeStop(f"operator: DISARM from the live view: obeyed at period {k} "
                           f"(t={t:.3f} s) {lag * 1e3:.2f} ms after the server received it")
        self._tune(cmd, k, t)

    def _tune(self, cmd: Tune, k: int, t: float) -> None:
        from cartpole.hil.live.tuning import set_gain

        ok, old, new, message = set_gain(self.ctrl, cmd.name, cmd.value)
        entry = {"k": k, "t": t, "name": cmd.name, "old": old}
        if ok:
            entry["new"] = new
            self.tunes.append(entry)
            if cmd.name in self.tunable:
                self.tunable[cmd.name] = (new, *self.tunable[cmd.name][1:])
            self.log.note("tune", k, f"{t:.6f}", cmd.name, repr(old), repr(new))
        else:
            entry.update(requested=cmd.value, message=message[:1000])
            self.refused.append(entry)
            self.log.note("tune refused", k, f"{t:.6f}", cmd.name, repr(old),
                          repr(cmd.value), entry["message"])
        self.write({"e": {"type": "tune", "ok": ok, **entry}})

    def summary(self) -> dict:
        """What the run's summary lists under ``live``: the tunes, the refusals, the DISARM."""
        out = {"tunes": list(self.tunes), "refused": list(self.refused),
               "rows_dropped": self.dropped, "decimation": self.every}
        if self.disarm is not None:
            cmd, k, lag = self.disarm
            out["disarm"] = {"period": k, "lag_s": lag, "client": cmd.client}
        return out
