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


class RigNode:
    """The network DAQ node: rig physics in real time behind the protocol.

    Parameters
    ----------
    host, port : str, int
        Where to listen (``port=0``: any free port; see :attr:`port`).
    params : plant.rig.RigParams
    place_deg : float or None
        Where the operator puts the pole after homing [deg from upright];
        None leaves it hanging.
    faults : dict
        Fault injection, times in seconds since the first READ:
        ``silent_after`` (stop answering), ``corrupt_after`` (corrupt every
        reply), ``delay_after`` with ``delay_ms`` (hold every reply),
        ``duplicate_every`` (send every n-th reply twice), ``glitch_at``
        (the pole counter jumps 500 counts), ``estop_at``.
    """

    def __init__(self, host="127.0.0.1", port=0, params: RigParams = RigParams(),
                 place_deg=None, faults=None):
        self.params = params
        self.physics = RigPhysics(params)
        self.encoders = Encoders(params)
        self.place_deg = place_deg
        self.faults = dict(faults or {})
        self.counters = Counters()
        self.reads = SeqFilter(self.counters)
        self.writes = SeqFilter(self.counters)
        self.controls = SeqFilter(self.counters)
        self.zero = zero_code(params)
        self.active = self.pending = self.zero
        self.estop = False
        self.glitch = 0
        self.last_write = None
        self.first_read = None
        self.replies = 0
        self.seq = 0
        self.peer = None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.port = self.sock.getsockname()[1]
        self._t0 = time.monotonic()
        self.physics.t = 0.0

    def now(self) -> float:
        return time.monotonic() - self._t0

    def _advance(self):
        t = self.now()
        if t > self.physics.t:
            self.physics.volts = dac_volts(self.active, self.params)
            self.physics.advance(t - self.physics.t)

    def _since_first(self):
        return 0.0 if self.first_read is None else self.now() - self.first_read

    def _send(self, data: bytes):
        f = self.faults
        since = self._since_first()
        if "silent_after" in f and since >= f["silent_after"]:
            return
        if "corrupt_after" in f and since >= f["corrupt_after"]:
            data = data[:-1] + bytes([data[-1] ^ 0xFF])
        if "delay_after" in f and since >= f["delay_after"]:
            time.sleep(f.get("delay_ms", 5.0) / 1000.0)
        self.sock.sendto(data, self.peer)
        self.replies += 1
        n = f.get("duplicate_every")
        if n and self.replies % int(n) == 0:
            self.sock.sendto(data, self.peer)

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
                self.physics.armed = True
                self.last_write = self.now()
        elif op == DISARM:
            self.physics.armed = False
            self.active = self.pending = self.zero
        elif op == HOME:
            self.encoders.home(self.physics.x)
            if self.place_deg is not None:
                self.physics.x = [math.radians(self.place_deg), 0.0, self.physics.x[2], 0.0]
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
        self.peer = addr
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
        """Run until ``duration`` seconds have passed (forever by default) or Ctrl-C.

        Waits for datagrams in ``select`` (measured here: busy polling instead
        made the reply latency's tail worse on a shared 2-core machine) and keeps
        the physics current between them.
        """
        end = None if duration is None else self.now() + duration
        self.sock.setblocking(False)
        gc.collect()
        gc.freeze()
        gc.disable()      # no collector pauses; the loop makes no reference cycles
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
            print(f"rig-emulator: rejected {self.counters.as_dict()}", file=log, flush=True)
