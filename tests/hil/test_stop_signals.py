"""SIGINT and SIGTERM to a real ``cartpole hil`` against a UDP node: after the first zero
the master sends no other code, whenever in the period the signal comes.

The node records every authenticated WRITE and CONTROL of its master, in the order they
arrived (loopback keeps the order they were sent in). A signal's zeroing is one WRITE of
the zero code and a CONTROL ZERO; the first CONTROL ZERO after the ARM marks it (or, had
the run stopped by itself first, the release's). From there on every WRITE must be the
zero code.
"""
import json
import queue
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from cartpole.hil import protocol as P
from plant.rig import RigParams, zero_code

ROOT = Path(__file__).resolve().parents[2]

# Every authenticated WRITE and CONTROL of the session's master, as it arrives.
NODE = """
import sys
from cartpole.hil import node as N
from cartpole.hil import protocol as P

class Recorder(N.RigNode):
    def handle(self, data, addr):
        super().handle(data, addr)
        if addr != self.peer or self._key is None:
            return
        try:
            kind, _, _, fields = P.unseal(self._key, data, self.session)
        except (P.ProtocolError, P.AuthenticationError):
            return
        if kind in (P.WRITE, P.CONTROL):
            print("W" if kind == P.WRITE else "C", self.session, fields[0], flush=True)

node = Recorder(port=0, key=P.load_key(sys.argv[1]), place_deg=6.0, duration=600,
                priority="normal")
print("port", node.port, flush=True)
node.serve(log=open(sys.argv[2], "w"))
"""

RUNS = 10                    # per signal: 20 runs, each signalled at a random instant
SEED = 24


def codes_after_the_first_zero(events, session):
    """The WRITE codes of ``session`` from the first CONTROL ZERO after its ARM on, and
    the code of the WRITE just before that ZERO (the zeroing's own)."""
    mine = [(kind, value) for kind, s, value in events if s == session]
    arm = mine.index(("C", P.ARM))
    zero = mine.index(("C", P.ZERO), arm)
    before = [v for kind, v in mine[:zero] if kind == "W"]
    return before[-1] if before else None, [v for kind, v in mine[zero:] if kind == "W"]


class Recorded:
    """A sim rig recording every code it puts out, whose ``during`` hook runs inside a
    write, where a signal handler may run."""

    def __init__(self):
        from cartpole.hil.rig import VirtualClock
        from cartpole.hil.rigs.sim import SimRig

        class Rig(SimRig):
            def write_code(rig, code):
                self.during(rig)
                self.codes.append(int(code))
                super().write_code(code)

            def zero_output(rig):
                self.codes.append(rig._zero)
                super().zero_output()

        self.codes, self.during = [], lambda rig: None
        self.rig = Rig(VirtualClock())


@pytest.mark.parametrize("when", ["before", "inside"])
def test_a_latched_rig_puts_out_nothing_but_zero_after_its_first_zero(when):
    # A handler's latch_zero() before a write, and inside one (after its code was chosen,
    # the race a real signal hits now and then): either way the codes end in zeros only.
    r = Recorded()
    zero = zero_code(r.rig.params)
    assert r.rig.write(5.0) != 0.0 and r.codes[-1] != zero
    if when == "before":
        r.rig.latch_zero()
    else:
        r.during = lambda rig: (setattr(r, "during", lambda rig: None), rig.latch_zero())
    r.codes.clear()
    applied = [r.rig.write(5.0) for _ in range(3)]
    first = r.codes.index(zero)
    assert r.rig.latched and set(r.codes[first:]) == {zero}, r.codes
    idle = r.rig.applied_force(zero)                   # what the zero code applies
    assert applied[1:] == [idle, idle]
    assert (applied[0] == idle) == (when == "before")  # inside: that write's code had left


@pytest.mark.realtime
def test_no_code_but_zero_leaves_the_master_after_a_stop_signal(fmus, tmp_path):
    key = tmp_path / "rig.key"
    P.create_key(key)
    node = subprocess.Popen([sys.executable, "-c", NODE, str(key), str(tmp_path / "node.err")],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)
    lines = queue.Queue()
    events = []                          # (kind, session, value), in arrival order

    def drain():                         # the node writes ~1000 lines a second: never block it
        for line in node.stdout:
            lines.put(line.split())

    threading.Thread(target=drain, daemon=True).start()
    zero = zero_code(RigParams())
    rng = random.Random(SEED)
    try:
        port = int(lines.get(timeout=60)[1])
        for run in range(2 * RUNS):
            sig = (signal.SIGINT, signal.SIGTERM)[run % 2]
            log = tmp_path / f"run{run}.csv"
            p = subprocess.Popen(
                [sys.executable, "-m", "cartpole", "hil", "--rig", f"udp://127.0.0.1:{port}",
                 "--controller-fmu", str(fmus[0]), "--key-file", str(key), "--log", str(log),
                 "--no-plots", "--stop-time", "30", "--priority", "normal",
                 # this checks the signal, not the timing of a busy VM
                 "--max-lateness", "1", "--max-late-periods", "1000", "--max-silence", "0.08"],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
            session = None
            try:
                while session is None:   # until this run's ARM reached the node
                    kind, s, value = lines.get(timeout=60)
                    events.append((kind, int(s), int(value)))
                    if kind == "C" and int(value) == P.ARM:
                        session = int(s)
                time.sleep(rng.uniform(0.02, 0.3))       # some instant of some period
                p.send_signal(sig)
                out, err = p.communicate(timeout=30)
            finally:
                p.kill()
            summary = json.loads(log.with_name(log.stem + "_summary.json").read_text())
            assert p.returncode == 3, err
            assert summary["stop_reason"].startswith(f"signal {sig.name}"), summary["stop_reason"]
            while True:                  # until its DISARM: the session's last datagram
                kind, s, value = lines.get(timeout=10)
                events.append((kind, int(s), int(value)))
                if kind == "C" and int(s) == session and int(value) == P.DISARM:
                    break
            own, after = codes_after_the_first_zero(events, session)
            assert own == zero, (run, sig.name, own)
            assert set(after) == {zero}, (run, sig.name, [c for c in after if c != zero])
    finally:
        node.terminate()
        node.communicate(timeout=10)
