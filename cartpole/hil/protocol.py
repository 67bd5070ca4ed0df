"""The UDP protocol between the HIL master and a network DAQ node, and the node itself.

Every datagram, little-endian::

    magic   4s   b"CPRG"
    version u8   1
    kind    u8   1 READ, 2 SAMPLE, 3 WRITE, 4 CONTROL, 5 ACK
    flags   u16  0 (reserved)
    seq     u32  the sender's sequence number, +1 per datagram of that kind
    t_ns    u64  the sender's monotonic clock when sent [ns]
    payload      by kind, below
    crc32   u32  zlib.crc32 of everything before it

Payloads::

    READ     (none)                       master -> node: sample now
    SAMPLE   echo u32, t_sample u64 [ns], pole i32, cart i32, status u16, dac u16,
             node_malformed u32, node_stale u32, node_duplicate u32
                                          node -> master; status bits: 0 armed,
                                          1 limit left, 2 limit right, 3 e-stop,
                                          4 a hard stop was hit
    WRITE    dac u16, pad u16             master -> node: the next DAC code
    CONTROL  op u8, pad 3                 master -> node: 1 arm, 2 disarm, 3 home, 4 zero
    ACK      echo u32, op u8, result u8, pad 2   node -> master; result 0 done, 1 refused

A datagram is *malformed* when it is short, its magic, version, kind or size
is wrong, or its checksum fails; *stale* when its sequence number (or, for a
SAMPLE, the READ it answers) is older than the newest one accepted;
*duplicated* when it equals it. Both sides drop and count all three.

The node samples when a READ arrives and applies a WRITE at the next sample
(the one-sample computation delay of the rig); it zeroes its output and
disarms by itself when no WRITE came for 100 ms while armed.

Sessions: the node serves one master at a time, session after session. A HOME
from a new address (a new master) starts a new session, which resets what the
last run left: the physics (pole hanging at rest, cart at the centre), the
rejection counters and sequence numbers, the fault latches (e-stop, glitch) and
the fault clock (the faults' times count from the session's first READ). While
the current master keeps the rig armed, a new master's HOME is refused (result
1); the node disarms by itself 100 ms after its master's last command. Datagrams
from any other address are dropped (and counted apart, ``RigNode.foreign``). The operator's placed pole (``--place-deg``) is
let go at ARM, so the catch does not depend on the master's start-up time.
"""
from __future__ import annotations

import gc
import math
import select
import socket
import struct
import sys
import time
import zlib

from plant.rig import Encoders, RigParams, RigPhysics, dac_volts, zero_code

from .rig import PRIORITIES, scheduling

MAGIC = b"CPRG"
VERSION = 1
READ, SAMPLE, WRITE, CONTROL, ACK = 1, 2, 3, 4, 5
ARM, DISARM, HOME, ZERO = 1, 2, 3, 4
HEADER = struct.Struct("<4sBBHIQ")
CRC = struct.Struct("<I")
PAYLOADS = {READ: struct.Struct("<"), SAMPLE: struct.Struct("<IQiiHHIII"),
            WRITE: struct.Struct("<H2x"), CONTROL: struct.Struct("<B3x"),
            ACK: struct.Struct("<IBB2x")}
ARMED, LIMIT_LEFT, LIMIT_RIGHT, ESTOP, END_STOP = 1, 2, 4, 8, 16
NODE_WATCHDOG_S = 0.1

__all__ = ["pack", "unpack", "ProtocolError", "Counters", "SeqFilter", "RigNode", "MAGIC",
           "VERSION", "READ", "SAMPLE", "WRITE", "CONTROL", "ACK", "ARM", "DISARM", "HOME",
           "ZERO", "NODE_WATCHDOG_S", "NODE_FAULTS"]


class ProtocolError(ValueError):
    """A malformed datagram."""


def pack(kind: int, seq: int, *fields, t_ns: int | None = None) -> bytes:
    body = HEADER.pack(MAGIC, VERSION, kind, 0, seq & 0xFFFFFFFF,
                       time.monotonic_ns() if t_ns is None else t_ns)
    body += PAYLOADS[kind].pack(*fields)
    return body + CRC.pack(zlib.crc32(body))


def unpack(data: bytes):
    """``(kind, seq, t_ns, fields)``; raises ProtocolError naming what is wrong."""
    if len(data) < HEADER.size + CRC.size:
        raise ProtocolError(f"short datagram ({len(data)} bytes)")
    magic, version, kind, _, seq, t_ns = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r}")
    if version != VERSION:
        raise ProtocolError(f"unsupported version {version}")
    if kind not in PAYLOADS:
        raise ProtocolError(f"unknown kind {kind}")
    if len(data) != HEADER.size + PAYLOADS[kind].size + CRC.size:
        raise ProtocolError(f"wrong size {len(data)} for kind {kind}")
    (crc,) = CRC.unpack_from(data, len(data) - CRC.size)
    if crc != zlib.crc32(data[:-CRC.size]):
        raise ProtocolError("checksum mismatch")
    return kind, seq, t_ns, PAYLOADS[kind].unpack_from(data, HEADER.size)


class Counters:
    """Datagrams rejected, by reason."""

    def __init__(self):
        self.malformed = self.stale = self.duplicate = 0

    def as_dict(self):
        return {"malformed": self.malformed, "stale": self.stale, "duplicate": self.duplicate}


class SeqFilter:
    """Accepts strictly increasing sequence numbers; counts the others."""

    def __init__(self, counters: Counters):
        self.last = -1
        self.counters = counters

    def accept(self, seq: int) -> bool:
        if seq == self.last:
            self.counters.duplicate += 1
            return False
        if seq < self.last:
            self.counters.stale += 1
            return False
        self.last = seq
        return True


NODE_FAULTS = ("silent_after", "corrupt_after", "delay_after", "delay_ms", "duplicate_every",
               "glitch_at", "estop_at")


def _check_node_options(port, place_deg, faults, duration) -> None:
    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port={port!r} is not allowed: an integer 0-65535 (0: any free one)")
    if place_deg is not None and not (number(place_deg) and -180.0 < place_deg <= 180.0):
        raise ValueError(f"place_deg={place_deg!r} is not allowed: degrees from upright in "
                         "(-180, 180], or none to leave the pole hanging")
    if duration is not None and not (number(duration) and duration > 0):
        raise ValueError(f"duration={duration!r} is not allowed: seconds > 0, or none")
    for name, value in faults.items():
        if name not in NODE_FAULTS:
            raise ValueError(f"fault {name!r} is not allowed: choose one of "
                             f"{', '.join(NODE_FAULTS)}")
        if name == "duplicate_every":
            ok = number(value) and value >= 1 and value == int(value)
            allowed = "an integer >= 1"
        else:
            ok = number(value) and value >= 0
            allowed = "a number >= 0"
        if not ok:
            raise ValueError(f"{name}={value!r} is not allowed: it must be {allowed}")


class RigNode:
    """The network DAQ node: rig physics in real time behind the protocol.

    Parameters
    ----------
    host, port : str, int
        Where to listen (``port=0``: any free port; see :attr:`port`).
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

    Raises ValueError naming a bad value, RuntimeError when the port cannot be bound.
    """

    def __init__(self, host="127.0.0.1", port=0, params: RigParams = RigParams(),
                 place_deg=None, faults=None, duration=None, priority="realtime"):
        _check_node_options(port, place_deg, dict(faults or {}), duration)
        if priority not in PRIORITIES:
            raise ValueError(f"priority={priority!r} is not allowed: choose "
                             f"{' or '.join(PRIORITIES)}")
        self.priority = priority
        self.duration = duration
        self.params = params
        self.place_deg = place_deg
        self.fault_plan = dict(faults or {})
        self.zero = zero_code(params)
        self.seq = 0
        self.peer = None
        self.sessions = 0
        self.foreign = 0                 # datagrams from addresses other than the session's
        self.log = None                  # where serve() reports sessions
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise RuntimeError(f"cannot listen on udp://{host}:{port} ({exc.strerror or exc}): "
                               "choose another --port or --host") from None
        self.port = self.sock.getsockname()[1]
        self._t0 = time.monotonic()
        self._new_session(None)

    def _new_session(self, peer) -> None:
        """Forget the last run: physics at rest, counters, fault latches, sequences."""
        self.physics = RigPhysics(self.params)
        self.physics.t = self.now()
        self.encoders = Encoders(self.params)
        self.faults = dict(self.fault_plan)      # a glitch fires once per session
        self.counters = Counters()
        self.reads = SeqFilter(self.counters)
        self.writes = SeqFilter(self.counters)
        self.controls = SeqFilter(self.counters)
        self.active = self.pending = self.zero
        self.estop = False
        self.glitch = 0
        self.last_write = None
        self.first_read = None
        self.replies = 0
        self.peer = peer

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
        f = self.faults
        since = self._since_first()
        if "silent_after" in f and since >= f["silent_after"]:
            return
        if "corrupt_after" in f and since >= f["corrupt_after"]:
            data = data[:-1] + bytes([data[-1] ^ 0xFF])
        if "delay_after" in f and since >= f["delay_after"]:
            time.sleep(f.get("delay_ms", 5.0) / 1000.0)
        to = self.peer if to is None else to
        self.sock.sendto(data, to)
        self.replies += 1
        n = f.get("duplicate_every")
        if n and self.replies % int(n) == 0:
            self.sock.sendto(data, to)

    def _sample(self, echo: int) -> bytes:
        f = self.faults
        since = self._since_first()
        if "estop_at" in f and since >= f["estop_at"]:
            self.estop = True
            self.physics.armed = False
        if "glitch_at" in f and since >= f["glitch_at"]:
            self.glitch = 500
            f.pop("glitch_at")
        # The command of the previous period reaches the DAC at this sample.
        self.active = self.pending if self.physics.armed else self.zero
        pole, cart = self.encoders.counts(self.physics.x)
        left, right = self.physics.limit_switches()
        status = ((ARMED if self.physics.armed else 0) | (LIMIT_LEFT if left else 0)
                  | (LIMIT_RIGHT if right else 0) | (ESTOP if self.estop else 0)
                  | (END_STOP if self.physics.end_stop_hits else 0))
        self.seq += 1
        c = self.counters
        return pack(SAMPLE, self.seq, echo, int(self.physics.t * 1e9), pole + self.glitch, cart,
                    status, self.active, c.malformed, c.stale, c.duplicate)

    def _control(self, seq, op) -> bytes:
        result = 0
        if op == ARM:
            if self.estop:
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
        self.seq += 1
        return pack(ACK, self.seq, seq, op, result)

    def handle(self, data: bytes, addr) -> None:
        try:
            kind, seq, _, fields = unpack(data)
        except ProtocolError:
            self.counters.malformed += 1
            return
        if addr != self.peer:
            if kind == CONTROL and fields[0] == HOME:
                if self.physics.armed:           # another master is running: refuse
                    self.seq += 1
                    self._send(pack(ACK, self.seq, seq, HOME, 1), to=addr)
                    return
                self._new_session(addr)
            elif self.peer is None:
                self.peer = addr                 # the first master, before it homes
            else:
                self.foreign += 1                # another master: an old one, or one
                return                           # that zeroes before it homes
            self.sessions += 1
            if self.log is not None:
                print(f"rig-emulator: session {self.sessions} from {addr[0]}:{addr[1]}",
                      file=self.log, flush=True)
        if kind == READ and self.reads.accept(seq):
            self._advance()
            if self.first_read is None:
                self.first_read = self.now()
            self._send(self._sample(seq))
        elif kind == WRITE and self.writes.accept(seq):
            if self.physics.armed:
                self.pending = fields[0]
                self.last_write = self.now()
        elif kind == CONTROL and self.controls.accept(seq):
            self._send(self._control(seq, fields[0]))
        elif kind not in (READ, WRITE, CONTROL):
            self.counters.malformed += 1

    def serve(self, duration: float | None = None, log=sys.stderr) -> None:
        """Run until ``duration`` seconds have passed (default: the node's ``duration``,
        None: forever) or Ctrl-C.

        Waits for datagrams in ``select`` (measured here: busy polling instead
        made the reply latency's tail worse on a shared 2-core machine) and keeps
        the physics current between them.
        """
        duration = self.duration if duration is None else duration
        end = None if duration is None else self.now() + duration
        self.log = log
        self.sock.setblocking(False)
        gc.collect()
        gc.freeze()
        gc.disable()      # no collector pauses; the loop makes no reference cycles
        with scheduling(self.priority) as got:
            print(f"rig-emulator: scheduling {got}", file=log, flush=True)
            self._serve(end, log)

    def _serve(self, end, log) -> None:
        try:
            while end is None or self.now() < end:
                ready, _, _ = select.select([self.sock], [], [], 0.001)
                if ready:
                    try:
                        data, addr = self.sock.recvfrom(2048)
                    except (BlockingIOError, ConnectionRefusedError):
                        continue
                    self.handle(data, addr)
                elif self.now() - self.physics.t > 0.002:
                    self._advance()
                if (self.physics.armed and self.last_write is not None
                        and self.now() - self.last_write > NODE_WATCHDOG_S):
                    self.physics.armed = False
                    self.active = self.pending = self.zero
                    print(f"rig-emulator: no command for {NODE_WATCHDOG_S * 1000:.0f} ms: "
                          "output zeroed, amplifier disabled", file=log, flush=True)
        except KeyboardInterrupt:
            pass
        finally:
            gc.enable()
            self.sock.close()
            print(f"rig-emulator: {self.sessions} sessions; the last one rejected "
                  f"{self.counters.as_dict()}; {self.foreign} datagrams from other masters "
                  "dropped", file=log, flush=True)
