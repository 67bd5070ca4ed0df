"""``udp://HOST:PORT``: the rig behind a network DAQ node (``cartpole rig-emulator``).

See :mod:`cartpole.hil.protocol` for the datagrams. Opening runs the session
handshake (HELLO, WELCOME) with the shared key; every read then sends a READ and
waits for the SAMPLE that answers it, up to ``timeout``; anything else that
arrives meanwhile is dropped and counted: from another address (*foreign*, not
looked at), failing its MAC or naming another session (*unauthenticated*),
malformed, stale or duplicated.
"""
from __future__ import annotations

import secrets
import select
import socket
import time
from urllib.parse import urlparse

from plant.rig import Encoders, RigParams, zero_code

from cartpole.hil import protocol as P
from cartpole.hil.rig import Rig, RigSample
from cartpole.errors import InvalidValueError, RunError

__all__ = ["UdpRig", "open_rig", "check_url"]

HANDSHAKE_TRIES = 3
REPLY_WAIT_S = 0.05           # how long a HELLO or a CONTROL waits for its answer


class UdpRig(Rig):
    """Client of a DAQ node.

    Parameters
    ----------
    host, port : str, int
    key : bytes
        The secret shared with the node (:func:`cartpole.hil.protocol.load_key`).
    timeout : float
        How long a read waits for its sample [s] (the master passes 0.8 period).
    clock : object with ``now()``, optional
        The run's clock: sample times are the node's sampling instants, put on it.

    Attributes
    ----------
    counters_local : protocol.Counters
        What this side rejected.
    node_counters : dict
        The node's rejections in this session, as its latest SAMPLE or ACK said.
    """

    write_delay_samples = 1     # the node applies a WRITE at its next sample

    def __init__(self, host: str, port: int, key: bytes, timeout: float = 6e-4, clock=None,
                 params: RigParams = RigParams()):
        P.check_key(key)
        self.host, self.port = host, port
        self.timeout = timeout
        self.clock = clock
        self.params = params
        self.encoders = Encoders(params)
        self._secret = key
        self.counters_local = P.Counters()
        self.node_counters = dict.fromkeys(P.REASONS, 0)
        self._samples = P.SeqFilter(self.counters_local)
        self.seq = {P.READ: 0, P.WRITE: 0, P.CONTROL: 0}
        self.sock = None
        self.peer = None
        self.session = 0
        self._key = None
        self._zero = zero_code(params)
        self._offset = None
        self._unawaited = set()          # CONTROL sequence numbers sent without waiting

    def open(self):
        self.peer = socket.getaddrinfo(self.host, self.port, socket.AF_INET,
                                       socket.SOCK_DGRAM)[0][4]
        # Not connect()ed: datagrams from other sources reach us, to be counted.
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self._handshake()
        except BaseException:
            self.close()
            raise

    def close(self):
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def _handshake(self):
        hello = P.hello_key(self._secret)
        for _ in range(HANDSHAKE_TRIES):
            nonce = secrets.token_bytes(P.NONCE_SIZE)
            self.sock.sendto(P.seal(hello, P.HELLO, 0, 0, nonce), self.peer)
            until = time.monotonic() + REPLY_WAIT_S
            while (got := self._datagram(until)) is not None:
                try:
                    kind, session = P.peek(got)
                    if kind != P.WELCOME:
                        raise P.AuthenticationError("not a WELCOME")   # no session yet
                    _, _, _, (echo, theirs, result) = P.unseal(hello, got, session)
                except P.ProtocolError:
                    self.counters_local.malformed += 1
                    continue
                except P.AuthenticationError:
                    self.counters_local.unauthenticated += 1
                    continue
                if echo != nonce:        # an answer to an earlier HELLO
                    self.counters_local.stale += 1
                    continue
                if result != 0:
                    raise RunError("the rig refused the session (is another master "
                                       "running against it, keeping it armed?)")
                self.session = session
                self._key = P.session_key(self._secret, nonce, theirs, session)
                return
        raise RunError(f"the rig at udp://{self.host}:{self.port} did not answer the "
                           "session handshake: is a node running there and reachable, and does "
                           "it hold the same key (--key-file)?")

    def _send(self, kind, *fields):
        self.seq[kind] += 1
        self.sock.sendto(P.seal(self._key, kind, self.session, self.seq[kind], *fields),
                         self.peer)
        return self.seq[kind]

    def _datagram(self, until: float):
        """The next datagram from the node before ``until`` (monotonic s), or None;
        datagrams from any other address are counted and dropped unread."""
        while True:
            left = until - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select([self.sock], [], [], left)
            if not ready:
                return None
            try:
                data, addr = self.sock.recvfrom(2048)
            except (BlockingIOError, ConnectionRefusedError):
                continue
            if addr != self.peer:
                self.counters_local.foreign += 1
                continue
            return data

    def _receive(self, until: float):
        """The next authenticated datagram of this session before ``until``, or None."""
        while (data := self._datagram(until)) is not None:
            try:
                return P.unseal(self._key, data, self.session)
            except P.ProtocolError:
                self.counters_local.malformed += 1
            except P.AuthenticationError:
                self.counters_local.unauthenticated += 1
        return None

    def _control(self, op, name):
        for _ in range(3):
            seq = self._send(P.CONTROL, op)
            until = time.monotonic() + REPLY_WAIT_S
            while (got := self._receive(until)) is not None:
                kind, _, _, fields = got
                if kind == P.ACK and fields[0] == seq:
                    self.node_counters = dict(zip(P.REASONS, fields[3:]))
                    if fields[2] != 0:
                        raise RunError(f"the rig refused {name}")
                    return
                self._unexpected(kind, fields)
        raise RunError(f"the rig at udp://{self.host}:{self.port} did not acknowledge {name}")

    def _unexpected(self, kind, fields):
        """An authenticated answer no one waits for now: the ACK of a ZERO sent without
        waiting (zero_output) is expected, anything else is stale (late, or replayed)."""
        if kind == P.ACK and fields[0] in self._unawaited:
            self._unawaited.discard(fields[0])
            self.node_counters = dict(zip(P.REASONS, fields[3:]))
        else:
            self.counters_local.stale += 1

    def arm(self):
        self._control(P.ARM, "arm (is the emergency stop pressed?)")

    def disarm(self):
        # Its ACK carries the node's final rejection counts of the session.
        if self.sock is not None:
            self._control(P.DISARM, "disarm")

    def home(self):
        self._control(P.HOME, "home")
        self.encoders.home([-3.141592653589793, 0.0, 0.0, 0.0])

    def read(self):
        seq = self._send(P.READ)
        until = time.monotonic() + self.timeout
        while (got := self._receive(until)) is not None:
            kind, _, _, fields = got
            if kind != P.SAMPLE:
                self._unexpected(kind, fields)
                continue
            echo, t_ns, pole, cart, status, _, *node = fields
            if echo != seq:
                if echo == self._samples.last:
                    self.counters_local.duplicate += 1
                else:
                    self.counters_local.stale += 1    # answers an earlier READ: too late
                continue
            if not self._samples.accept(echo):
                continue
            self.node_counters = dict(zip(P.REASONS, node))
            t_node = t_ns * 1e-9
            if self._offset is None:
                self._offset = (self.clock.now() if self.clock else 0.0) - t_node
            theta, x = self.encoders.si(pole, cart)
            return RigSample(t_node + self._offset, pole, cart, theta, x,
                             bool(status & P.LIMIT_LEFT), bool(status & P.LIMIT_RIGHT),
                             bool(status & P.ESTOP), bool(status & P.ARMED))
        return None

    def write_code(self, code: int):
        self._send(P.WRITE, int(code))

    def zero_output(self):
        try:
            if self.sock is not None and self._key is not None:
                self._send(P.WRITE, self._zero)
                self._unawaited.add(self._send(P.CONTROL, P.ZERO))
        except Exception:
            pass

    def counters(self) -> dict:
        return {"master_rejected": self.counters_local.as_dict(),
                "node_rejected": dict(self.node_counters)}


def _host_port(url: str):
    u = urlparse(url)
    try:
        port = u.port
    except ValueError:                   # a port that is not a number or out of range
        port = None
    if u.scheme != "udp" or not u.hostname or not port:
        raise InvalidValueError(f"rig={url!r} is not allowed: write udp://HOST:PORT "
                         "(PORT 1-65535)")
    return u.hostname, port


def check_url(url: str) -> None:
    """Raise ValueError unless ``url`` is ``udp://HOST:PORT`` with a host that resolves."""
    host, port = _host_port(url)
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise InvalidValueError(f"rig={url!r} is not allowed: host {host!r} cannot be resolved "
                         f"({exc})") from None


def open_rig(url: str, clock=None, timeout: float = 6e-4, key: bytes | None = None,
             params: RigParams = RigParams(), **options) -> UdpRig:
    """The node at ``url``; ``key``: the shared secret (``protocol.load_key``); ``params``:
    the calibration the node runs with (its rig file's, ``cartpole rig-emulator
    --rig-file``)."""
    host, port = _host_port(url)
    if key is None:
        raise InvalidValueError(f"rig={url!r} needs the shared key: pass key=load_key(PATH) "
                         "(cartpole hil --key-file)")
    return UdpRig(host, port, key, timeout=timeout, clock=clock, params=params)
