"""``udp://HOST:PORT``: the rig behind a network DAQ node (``cartpole rig-emulator``).

See :mod:`cartpole.hil.protocol` for the datagrams. Every read sends a READ and
waits for the SAMPLE that answers it, up to ``timeout``; anything else that
arrives meanwhile is dropped and counted.
"""
from __future__ import annotations

import select
import socket
import time
from urllib.parse import urlparse

from plant.rig import Encoders, RigParams, zero_code

from .. import protocol as P
from ..rig import Rig, RigSample


class UdpRig(Rig):
    """Client of a DAQ node.

    Parameters
    ----------
    host, port : str, int
    timeout : float
        How long a read waits for its sample [s] (the master passes 0.6 period).
    clock : object with ``now()``, optional
        The run's clock: sample times are the node's sampling instants, put on it.
    """

    def __init__(self, host: str, port: int, timeout: float = 6e-4, clock=None,
                 params: RigParams = RigParams()):
        self.host, self.port = host, port
        self.timeout = timeout
        self.clock = clock
        self.params = params
        self.encoders = Encoders(params)
        self.counters_local = P.Counters()
        self.node_counters = {}
        self._samples = P.SeqFilter(self.counters_local)
        self.seq = {P.READ: 0, P.WRITE: 0, P.CONTROL: 0}
        self.sock = None
        self._zero = zero_code(params)
        self._offset = None

    def open(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect((self.host, self.port))
        self.sock.setblocking(False)

    def close(self):
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def _send(self, kind, *fields):
        self.seq[kind] += 1
        self.sock.send(P.pack(kind, self.seq[kind], *fields))
        return self.seq[kind]

    def _receive(self, until: float):
        """The next well-formed datagram before ``until`` (monotonic s), or None."""
        while True:
            left = until - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select([self.sock], [], [], left)
            if not ready:
                return None
            try:
                data = self.sock.recv(2048)
            except (BlockingIOError, ConnectionRefusedError):
                continue
            try:
                return P.unpack(data)
            except P.ProtocolError:
                self.counters_local.malformed += 1

    def _control(self, op, name):
        for _ in range(3):
            seq = self._send(P.CONTROL, op)
            until = time.monotonic() + 0.05
            while (got := self._receive(until)) is not None:
                kind, _, _, fields = got
                if kind == P.ACK and fields[0] == seq:
                    if fields[2] != 0:
                        raise RuntimeError(f"the rig refused {name}")
                    return
        raise RuntimeError(f"the rig at udp://{self.host}:{self.port} did not acknowledge {name}")

    def arm(self):
        self._control(P.ARM, "arm (is the emergency stop pressed?)")

    def disarm(self):
        if self.sock is not None:
            self._control(P.DISARM, "disarm")

    def home(self):
        # A node refuses a new master's home while another one keeps it armed.
        self._control(P.HOME, "home: is a node running there and reachable, and no other "
                              "master armed on it?")
        self.encoders.home([-3.141592653589793, 0.0, 0.0, 0.0])

    def read(self):
        seq = self._send(P.READ)
        until = time.monotonic() + self.timeout
        while (got := self._receive(until)) is not None:
            kind, _, _, fields = got
            if kind != P.SAMPLE:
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
            self.node_counters = dict(zip(("malformed", "stale", "duplicate"), node))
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
            if self.sock is not None:
                self._send(P.WRITE, self._zero)
                self._send(P.CONTROL, P.ZERO)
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
        raise ValueError(f"rig={url!r} is not allowed: write udp://HOST:PORT "
                         "(PORT 1-65535)")
    return u.hostname, port


def check_url(url: str) -> None:
    """Raise ValueError unless ``url`` is ``udp://HOST:PORT`` with a host that resolves."""
    host, port = _host_port(url)
    try:
        socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise ValueError(f"rig={url!r} is not allowed: host {host!r} cannot be resolved "
                         f"({exc})") from None


def open_rig(url: str, clock=None, timeout: float = 6e-4, **options) -> UdpRig:
    host, port = _host_port(url)
    return UdpRig(host, port, timeout=timeout, clock=clock)
