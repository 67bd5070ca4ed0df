"""The network DAQ node behind ``cartpole rig-emulator``: the rig physics in real time,
speaking the UDP protocol of :mod:`cartpole.hil.protocol` (whose docstring says what
the node does: sessions, rejections, its watchdog).
"""
from __future__ import annotations

import gc
import math
import secrets
import select
import socket
import sys
import time

from plant.rig import Encoders, RigParams, RigPhysics, dac_volts, zero_code

from cartpole.hil.faults import NODE_FAULTS, FaultInjector, check_faults
from cartpole.results.outputs import count_text
from cartpole.hil.protocol import (ACK, ALWAYS_OBEYED, ARM, ARMED, CONTROL, DISARM, END_STOP,
                                   ESTOP, HELLO, HELLOS_REMEMBERED, HOME, LIMIT_LEFT, LIMIT_RIGHT, MAX_OFFERS,
                                   NODE_WATCHDOG_S, NONCE_SIZE, READ, SAMPLE, WELCOME, WRITE,
                                   ZERO, AuthenticationError, Counters, ProtocolError,
                                   SeqFilter, check_key, hello_key, is_loopback, peek, seal,
                                   session_key, unseal)
from cartpole.hil.rig import PRIORITIES, scheduling
from cartpole.errors import InvalidValueError, RunError

__all__ = ["RigNode", "check_node_options", "NODE_FAULTS"]


def check_node_options(port, place_deg, faults, duration) -> None:
    """Raise ValueError naming a bad option of :class:`RigNode` (nothing else is done)."""
    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise InvalidValueError(f"port={port!r} is not allowed: an integer 0-65535 (0: any free one)")
    if place_deg is not None and not (number(place_deg) and -180.0 < place_deg <= 180.0):
        raise InvalidValueError(f"place_deg={place_deg!r} is not allowed: degrees from upright in "
                         "(-180, 180], or none to leave the pole hanging")
    if duration is not None and not (number(duration) and duration > 0):
        raise InvalidValueError(f"duration={duration!r} is not allowed: seconds > 0, or none")
    check_faults(faults, NODE_FAULTS, prefix="")


class RigNode:
    """The network DAQ node: rig physics in real time behind the protocol.

    Parameters
    ----------
    host, port : str, int
        Where to listen (``port=0``: any free port; see :attr:`port`).
    key : bytes
        The shared secret (16 to 64 bytes; :func:`load_key`).
    params : plant.rig.RigParams
    place_deg : float or None
        Where the operator holds the pole after homing and lets go at arming
        [deg from upright]; None leaves it hanging.
    faults : dict
        Fault injection, times in seconds since the session's first READ:
        ``silent_after`` (stop answering), ``corrupt_after`` (corrupt every
        reply), ``delay_after`` with ``delay_ms`` (hold every reply),
        ``duplicate_every`` (send every n-th reply twice), ``glitch_at``
        (the pole counter jumps 500 counts), ``estop_at``.
    duration : float or None
        How long :meth:`serve` runs by default [s]; None: until Ctrl-C.
    priority : str
        ``"realtime"`` (SCHED_FIFO while serving, when permitted) or ``"normal"``:
        see :func:`cartpole.hil.rig.scheduling`.
    allow_remote : bool
        Needed to listen on an address that is not a loopback one.

    Attributes
    ----------
    counters : Counters
        The current session's rejections (before the first session: since start).
    totals : Counters
        Every session's, added up when a session ends (:meth:`all_rejected`).

    Raises ValueError naming a bad value, RuntimeError when the port cannot be bound.
    """

    def __init__(self, host="127.0.0.1", port=0, params: RigParams = RigParams(),
                 place_deg=None, faults=None, duration=None, priority="realtime", *,
                 key: bytes, allow_remote=False):
        check_node_options(port, place_deg, dict(faults or {}), duration)
        if priority not in PRIORITIES:
            raise InvalidValueError(f"priority={priority!r} is not allowed: choose "
                             f"{' or '.join(PRIORITIES)}")
        check_key(key)
        if not allow_remote and not is_loopback(host):
            raise InvalidValueError(f"host={host!r} is not allowed without allow_remote: it is not a "
                             "loopback address, where anyone who can reach it can try to talk "
                             "to the node")
        self.priority = priority
        self.duration = duration
        self.params = params
        self.place_deg = place_deg
        self.fault_plan = check_faults(dict(faults or {}), NODE_FAULTS, prefix="")
        self.zero = zero_code(params)
        self._secret = key
        self._hello_key = hello_key(key)
        self.seq = 0
        self.peer = None                 # the session's master, (address, port)
        self.session = 0                 # its id; 0: no session
        self._key = None                 # its key
        self.offers = {}                 # peer: (session, key) of WELCOMEs not yet taken up
        self._hellos = {}                # the last HELLOS_REMEMBERED masters' nonces, in order
        self.sessions = 0
        self.datagrams = 0               # every datagram received, valid or not
        self.totals = Counters()
        self.counters = Counters()
        self.log = None                  # where serve() reports sessions
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise RunError(f"cannot listen on udp://{host}:{port} ({exc.strerror or exc}): "
                               "choose another --port or --host") from None
        self.port = self.sock.getsockname()[1]
        self._t0 = time.monotonic()
        self._new_session(None)

    def all_rejected(self) -> dict:
        """Every rejection since the node started, by reason."""
        out = Counters()
        out.add(self.totals)
        out.add(self.counters)
        return out.as_dict()

    def _new_session(self, peer) -> None:
        """Forget the last run: physics at rest, counters, fault latches, sequences."""
        self.physics = RigPhysics(self.params)
        self.physics.t = self.now()
        self.encoders = Encoders(self.params)
        self.faults = FaultInjector(self.fault_plan)   # a glitch fires once per session
        self.totals.add(self.counters)
        self.counters = Counters()
        self.reads = SeqFilter(self.counters)
        self.writes = SeqFilter(self.counters)
        self.controls = SeqFilter(self.counters)
        self.seq = 0
        self.active = self.pending = self.zero
        self.last_write = None
        self.first_read = None
        self.replies = 0
        self.peer = peer
        self._refused = set()            # addresses told this session that the rig is armed

    def now(self) -> float:
        return time.monotonic() - self._t0

    def _advance(self):
        t = self.now()
        if t > self.physics.t:
            self.physics.volts = dac_volts(self.active, self.params)
            self.physics.advance(t - self.physics.t)

    def _since_first(self):
        return 0.0 if self.first_read is None else self.now() - self.first_read

    def _send(self, data: bytes, to=None):
        faults = self.faults
        since = self._since_first()
        if faults.due("silent_after", since):
            return
        if faults.due("corrupt_after", since):
            data = data[:-1] + bytes([data[-1] ^ 0xFF])
        if faults.due("delay_after", since):
            time.sleep(faults.plan.get("delay_ms", 5.0) / 1000.0)
        to = self.peer if to is None else to
        self.sock.sendto(data, to)
        self.replies += 1
        n = faults.plan.get("duplicate_every")
        if n and self.replies % int(n) == 0:
            self.sock.sendto(data, to)

    def _reply(self, kind, *fields) -> bytes:
        self.seq += 1
        return seal(self._key, kind, self.session, self.seq, *fields)

    def _sample(self, echo: int) -> bytes:
        faults = self.faults
        faults.at_sample(self._since_first(), self.physics)
        # The command of the previous period reaches the DAC at this sample.
        self.active = self.pending if self.physics.armed else self.zero
        pole, cart = self.encoders.counts(self.physics.x)
        left, right = self.physics.limit_switches()
        status = ((ARMED if self.physics.armed else 0) | (LIMIT_LEFT if left else 0)
                  | (LIMIT_RIGHT if right else 0) | (ESTOP if faults.estop else 0)
                  | (END_STOP if self.physics.end_stop_hits else 0))
        return self._reply(SAMPLE, echo, int(self.physics.t * 1e9), pole + faults.glitch, cart,
                           status, self.active, *self.counters.wire())

    def _control(self, seq, op) -> bytes:
        result = 0
        if op == ARM:
            if self.faults.estop:
                result = 1
            else:
                if not self.physics.armed and self.place_deg is not None:
                    # The operator lets go of the placed pole as the amplifier comes on.
                    self._advance()
                    self.physics.x = [math.radians(self.place_deg), 0.0, self.physics.x[2],
                                      0.0]
                self.physics.armed = True
                self.last_write = self.now()
        elif op == DISARM:
            self.physics.armed = False
            self.active = self.pending = self.zero
        elif op == HOME:
            self.encoders.home(self.physics.x)
        elif op == ZERO:
            self.active = self.pending = self.zero
        else:
            result = 1
        return self._reply(ACK, seq, op, result, *self.counters.wire())

    def _say(self, text: str) -> None:
        if self.log is not None:
            print(f"rig-emulator: {text}", file=self.log, flush=True)

    def _hello(self, data: bytes, addr) -> None:
        """A master asks for a session: WELCOME it (pending until it uses the key), or
        refuse while the current master keeps the rig armed."""
        try:
            _, _, _, (nonce,) = unseal(self._hello_key, data, 0)
        except AuthenticationError:      # no reply: nothing to reflect, nothing learned
            self.counters.unauthenticated += 1
            return
        if nonce in self._hellos:        # a replay: no answer, no offer
            self.counters.stale += 1
            return
        self._hellos[nonce] = None
        if len(self._hellos) > HELLOS_REMEMBERED:
            del self._hellos[next(iter(self._hellos))]
        if self.physics.armed:
            if addr != self.peer:
                self.counters.foreign += 1
            self.sock.sendto(seal(self._hello_key, WELCOME, 0, 0, nonce, bytes(NONCE_SIZE), 1),
                             addr)
            if addr not in self._refused:    # said once per address and session
                self._refused.add(addr)
                self._say(f"refused a session from {addr[0]}:{addr[1]}: the rig is armed by "
                          f"{self.peer[0]}:{self.peer[1]}")
            return
        mine = secrets.token_bytes(NONCE_SIZE)
        session = secrets.randbits(64) or 1
        # One offer per address, a few at most: a HELLO replayed from elsewhere cannot
        # displace the offer of a master that is connecting.
        self.offers.pop(addr, None)
        while len(self.offers) >= MAX_OFFERS:
            del self.offers[next(iter(self.offers))]
        self.offers[addr] = (session, session_key(self._secret, nonce, mine, session))
        self.sock.sendto(seal(self._hello_key, WELCOME, session, 0, nonce, mine, 0), addr)

    def handle(self, data: bytes, addr) -> None:
        """One datagram from ``addr``: obeyed, answered, or dropped and counted."""
        try:
            kind, session = peek(data)
        except ProtocolError:
            if addr == self.peer:
                self.counters.malformed += 1
            else:
                self.counters.foreign += 1
            return
        if kind == HELLO:
            self._hello(data, addr)
            return
        offer = self.offers.get(addr)
        offered = offer is not None and (session == offer[0] or addr != self.peer)
        if offered:
            expect, key = offer
        elif addr == self.peer:
            key, expect, offered = self._key, self.session, False
        else:
            self.counters.foreign += 1   # not the session's master: not even looked at
            return
        try:
            kind, seq, _, fields = unseal(key, data, expect)
        except AuthenticationError:
            self.counters.unauthenticated += 1
            return
        if offered:                      # the new master has proven it holds the key
            del self.offers[addr]
            if self.physics.armed:       # armed by the current master meanwhile: not now
                self.counters.foreign += 1
                return
            self.offers.clear()
            self.session, self._key = offer
            self._new_session(addr)
            self.sessions += 1
            self._say(f"session {self.sessions} from {addr[0]}:{addr[1]}")
        if kind == READ:
            if self.reads.accept(seq):
                self._advance()
                if self.first_read is None:
                    self.first_read = self.now()
                self._send(self._sample(seq))
        elif kind == WRITE:
            if fields[0] > self.params.dac_levels:   # no such code: the master's mistake
                self.counters.malformed += 1
            elif self.writes.accept(seq) and self.physics.armed:
                self.pending = fields[0]
                self.last_write = self.now()
        elif kind == CONTROL:
            op = fields[0]
            # A replay is counted (stale or duplicate); only a DISARM is obeyed all the same.
            if self.controls.accept(seq) or op in ALWAYS_OBEYED:
                self._send(self._control(seq, op))
        else:                            # a node's own kind sent to it: not the master's
            self.counters.malformed += 1

    def watchdog(self) -> bool:
        """Zero and disarm when armed and no WRITE or ARM came for NODE_WATCHDOG_S; True then."""
        if (self.physics.armed and self.last_write is not None
                and self.now() - self.last_write > NODE_WATCHDOG_S):
            self.physics.armed = False
            self.active = self.pending = self.zero
            self._say(f"no command for {NODE_WATCHDOG_S * 1000:.0f} ms: output zeroed, "
                      "amplifier disabled")
            return True
        return False

    def stop(self) -> None:
        """Make :meth:`serve`, running in another thread, return within a millisecond."""
        self._stopped = True

    def serve(self, duration: float | None = None, log=None, signalled=None) -> None:
        """Run until ``duration`` seconds have passed (default: the node's ``duration``,
        None: forever), Ctrl-C or, when given, ``signalled()`` names a signal (the yield of
        :func:`cartpole.signals.deferred_signals`), saying what happens on ``log`` (default:
        the ``sys.stderr`` of the moment).

        Waits for datagrams in ``select`` (measured here: busy polling instead
        made the reply latency's tail worse on a shared 2-core machine) and keeps
        the physics current between them.
        """
        duration = self.duration if duration is None else duration
        end = None if duration is None else self.now() + duration
        self.log = sys.stderr if log is None else log
        self._stopped = False
        self._serving_s = duration
        self.sock.setblocking(False)
        gc.collect()
        gc.freeze()
        gc.disable()      # no collector pauses; the loop makes no reference cycles
        with scheduling(self.priority) as got:
            print(f"rig-emulator: scheduling {got}", file=self.log, flush=True)
            self._serve(end, self.log, signalled or (lambda: None))

    def _serve(self, end, log, signalled) -> None:
        why = "asked to stop"            # by stop(), from another thread
        try:
            while (end is None or self.now() < end) and not self._stopped:
                if signalled():
                    why = f"by {signalled()}"
                    break
                ready, _, _ = select.select([self.sock], [], [], 0.001)
                if ready:
                    try:
                        data, addr = self.sock.recvfrom(2048)
                    except (BlockingIOError, ConnectionRefusedError):
                        continue
                    self.datagrams += 1
                    self.handle(data, addr)
                elif self.now() - self.physics.t > 0.002:
                    self._advance()
                self.watchdog()
            if not self._stopped and not signalled():
                why = f"its duration of {self._serving_s:g} s ended"
        except KeyboardInterrupt:
            why = "interrupted"
        except BaseException as exc:
            why = f"failed: {type(exc).__name__}: {exc}"
            raise
        finally:
            gc.enable()
            self.sock.close()
            print(f"rig-emulator: stopped ({why}) after {self.datagrams} datagrams received",
                  file=log, flush=True)
            print(f"rig-emulator: {count_text(self.sessions, 'session')} served; datagrams "
                  f"rejected in the last: {_rejected(self.counters.as_dict())}; in all, and "
                  f"before any: {_rejected(self.all_rejected())}", file=log, flush=True)


def _rejected(counts: dict) -> str:
    """``{"malformed": 2, "stale": 0}`` in words: ``2 malformed``; ``none``."""
    return ", ".join(f"{n} {why}" for why, n in counts.items() if n) or "none"
