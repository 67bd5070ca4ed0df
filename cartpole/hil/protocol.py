"""The UDP protocol between the HIL master and a network DAQ node (the node: :mod:`.node`).

Version 2: authenticated datagrams in sessions. Every datagram, little-endian::

    magic    4s   b"CPRG"
    version  u8   2
    kind     u8   1 READ, 2 SAMPLE, 3 WRITE, 4 CONTROL, 5 ACK, 6 HELLO, 7 WELCOME
    flags    u16  0 (reserved)
    session  u64  the session's id (0 in a HELLO)
    seq      u64  the sender's sequence number, +1 per datagram of that kind, from 1 in
                  each session
    t_ns     u64  the sender's monotonic clock when sent [ns]
    payload       by kind, below
    mac      16s  keyed BLAKE2b (16 bytes) of everything before it

Payloads::

    READ     (none)                         master -> node: sample now
    SAMPLE   echo u64, t_sample u64 [ns], pole i32, cart i32, status u16, dac u16,
             node counters 5 x u32          node -> master; status bits: 0 armed,
                                            1 limit left, 2 limit right, 3 e-stop,
                                            4 a hard stop was hit
    WRITE    dac u16, pad u16               master -> node: the next DAC code
    CONTROL  op u8, pad 3                   master -> node: 1 arm, 2 disarm, 3 home, 4 zero
    ACK      echo u64, op u8, result u8, pad 2, node counters 5 x u32
                                            node -> master; result 0 done, 1 refused
    HELLO    nonce 16s                      master -> node: open a session
    WELCOME  echo 16s, nonce 16s, result u8, pad 7
                                            node -> master; result 0 open, 1 refused

The node counters are its rejections in the session, in the order of
:data:`REASONS` (malformed, unauthenticated, foreign, stale, duplicate): the
master keeps the latest ones, so the run's summary holds the node's own count
(the ACK of the master's last DISARM carries the final one).

**Keys.** Both ends hold the same secret key (16 to 64 bytes, a file of hex
digits owned by the user who runs the command and readable by that user only:
:func:`load_key`, :func:`create_key`).
HELLO and WELCOME are authenticated with a key derived from it (BLAKE2b keyed
with the secret, personalization ``cpsmc-v2-hello``). Every other datagram
with the session key, BLAKE2b keyed with the secret over the master's nonce,
the node's nonce and the session id (personalization ``cpsmc-v2-session``):
fresh random nonces (:mod:`secrets`) on both sides make every session's key
new, so a datagram recorded in an earlier session fails the MAC in a later one.

**Handshake.** The master sends HELLO with a fresh nonce; the node answers an
authenticated HELLO with WELCOME (the master's nonce echoed, its own, a random
session id in the header) and holds the new session as offered (one offer per
address, eight at most); the master's
first datagram under the new session key (from the HELLO's address and port)
opens it. Only then does the node drop the last session: the physics are reset
(pole hanging at rest, cart at the centre), the rejection counters, sequence
numbers, fault latches (e-stop, glitch) and fault clock (the faults' times
count from the session's first READ) start afresh, and the node binds to that
master's (address, port). While the session's master keeps the rig armed, a
HELLO is refused (WELCOME result 1); the node disarms by itself 100 ms after
its master's last WRITE or ARM, and takes a new master's HELLO from then on.
The node remembers the nonces of the last 4096 HELLOs: a replayed one is
dropped and counted stale, unanswered (it would otherwise buy an offer, and a
WELCOME to whatever address it came from); an older one gets a WELCOME whose
session no one without the key can open.

**Rejections**, counted on both sides by reason: *malformed* (from the
session's peer: short, wrong magic, version, kind or size); *foreign* (from
any other address and port, except a HELLO to the node: not even its MAC is
computed); *unauthenticated* (its MAC fails, or it names another session; a
HELLO with a bad MAC); *stale* (authenticated, but its sequence number, or for
a SAMPLE the READ it answers, is older than the newest one accepted);
*duplicate* (equal to it). A DISARM from the session's master is obeyed
whatever its sequence number (counted stale or duplicate all the same): it can
only make the rig safe, and a replayed one stops the run visibly (the master
sees the rig disarmed). Every other command, ZERO included, is obeyed only
when fresh: a replayed ZERO would hold the output at zero, unseen, while the
master balances. Sequence numbers are 64 bits and only authenticated datagrams
move them, so nothing but the master's own datagrams can block its commands.

The node samples when a READ arrives and applies a WRITE at the next sample
(the one-sample computation delay of the rig); it zeroes its output and
disarms by itself when no WRITE came for 100 ms while armed. The operator's
placed pole (``--place-deg``) is let go at ARM, so the catch does not depend
on the master's start-up time.

What the link does not protect against (docs/explanation/threat-model.md): anyone holding the key or root on either host, flooding, eavesdropping
(authenticated, not encrypted), delays (caught by the watchdogs only).
"""
from __future__ import annotations

import hashlib
import hmac
import ipaddress
import math
import os
import secrets
import socket
import stat
import struct
import tempfile
import time
from pathlib import Path

from cartpole.errors import CartpoleError, InvalidValueError
from cartpole.hil import RESULTS_DIR

MAGIC = b"CPRG"
VERSION = 2
READ, SAMPLE, WRITE, CONTROL, ACK, HELLO, WELCOME = 1, 2, 3, 4, 5, 6, 7
ARM, DISARM, HOME, ZERO = 1, 2, 3, 4
ALWAYS_OBEYED = (DISARM,)            # whatever its sequence number: it only makes the rig safe
HELLOS_REMEMBERED = 4096             # masters' nonces the node knows: a replayed HELLO is stale
HEADER = struct.Struct("<4sBBHQQQ")
MAC_SIZE = 16
NONCE_SIZE = 16
REASONS = ("malformed", "unauthenticated", "foreign", "stale", "duplicate")
PAYLOADS = {READ: struct.Struct("<"), SAMPLE: struct.Struct("<QQiiHH5I"),
            WRITE: struct.Struct("<H2x"), CONTROL: struct.Struct("<B3x"),
            ACK: struct.Struct("<QBB2x5I"), HELLO: struct.Struct(f"<{NONCE_SIZE}s"),
            WELCOME: struct.Struct(f"<{NONCE_SIZE}s{NONCE_SIZE}sB7x")}
SIZES = {kind: HEADER.size + p.size + MAC_SIZE for kind, p in PAYLOADS.items()}
ARMED, LIMIT_LEFT, LIMIT_RIGHT, ESTOP, END_STOP = 1, 2, 4, 8, 16
NODE_WATCHDOG_S = 0.1
MAX_OFFERS = 8                       # sessions offered (WELCOME sent) and not yet taken up
KEY_BYTES = (16, 64)                 # the shared key's allowed length (BLAKE2b takes 64)
NEW_KEY_BYTES = 32
DEFAULT_KEY_FILE = RESULTS_DIR / "rig.key"
# What to do when the key file is missing (load_key's ``missing``), for every master.
MISSING_KEY = ("start cartpole rig-emulator on this machine once (on loopback it creates "
               "that file), or copy the node's key file here (mode 0600), or give --key-file "
               "PATH")

__all__ = ["MISSING_KEY", "pack", "seal", "unseal", "peek", "hello_key", "session_key", "ProtocolError",
           "AuthenticationError", "Counters", "SeqFilter", "load_key", "create_key",
           "is_loopback", "check_key", "MAGIC", "VERSION", "READ", "SAMPLE", "WRITE",
           "CONTROL", "ACK", "HELLO", "WELCOME", "ARM", "DISARM", "HOME", "ZERO",
           "ALWAYS_OBEYED", "HELLOS_REMEMBERED", "REASONS", "NODE_WATCHDOG_S", "MAX_OFFERS",
           "KEY_BYTES",
           "DEFAULT_KEY_FILE", "MAC_SIZE", "NONCE_SIZE", "link_cost_us"]


class ProtocolError(CartpoleError, ValueError):
    """A malformed datagram."""


class AuthenticationError(CartpoleError, ValueError):
    """A datagram whose MAC fails, or that belongs to another session."""


def _mac(key: bytes, data) -> bytes:
    return hashlib.blake2b(data, key=key, digest_size=MAC_SIZE).digest()


def hello_key(secret: bytes) -> bytes:
    """The key of HELLO and WELCOME, derived from the shared secret."""
    return hashlib.blake2b(b"", key=secret, person=b"cpsmc-v2-hello").digest()[:32]


def session_key(secret: bytes, master_nonce: bytes, node_nonce: bytes, session: int) -> bytes:
    """The key of one session: new with every pair of nonces."""
    return hashlib.blake2b(master_nonce + node_nonce + session.to_bytes(8, "little"),
                           key=secret, person=b"cpsmc-v2-session").digest()[:32]


def seal(key: bytes, kind: int, session: int, seq: int, *fields, t_ns: int | None = None) -> bytes:
    """One datagram: header, payload, MAC under ``key``."""
    body = HEADER.pack(MAGIC, VERSION, kind, 0, session, seq,
                       time.monotonic_ns() if t_ns is None else t_ns) + PAYLOADS[kind].pack(*fields)
    return body + _mac(key, body)


pack = seal


def peek(data: bytes) -> tuple[int, int]:
    """``(kind, session)`` of a well-formed datagram, MAC unchecked; raises ProtocolError
    naming what is wrong (short, magic, version, kind, size)."""
    if len(data) < HEADER.size + MAC_SIZE:
        raise ProtocolError(f"short datagram ({len(data)} bytes)")
    magic, version, kind, _, session, _, _ = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r}")
    if version != VERSION:
        raise ProtocolError(f"unsupported version {version}")
    size = SIZES.get(kind)
    if size is None:
        raise ProtocolError(f"unknown kind {kind}")
    if len(data) != size:
        raise ProtocolError(f"wrong size {len(data)} for kind {kind}")
    return kind, session


def unseal(key: bytes, data: bytes, session: int):
    """``(kind, seq, t_ns, fields)`` of a datagram of ``session`` authenticated with
    ``key``; raises ProtocolError (malformed) or AuthenticationError, before any field
    but the header's kind and session is read."""
    kind, got = peek(data)
    if got != session:
        raise AuthenticationError(f"session {got:#x}, not this one")
    if not hmac.compare_digest(_mac(key, memoryview(data)[:-MAC_SIZE]), data[-MAC_SIZE:]):
        raise AuthenticationError("MAC mismatch")
    _, _, _, _, _, seq, t_ns = HEADER.unpack_from(data)
    return kind, seq, t_ns, PAYLOADS[kind].unpack_from(data, HEADER.size)


class Counters:
    """Datagrams rejected, by reason (:data:`REASONS`)."""

    __slots__ = REASONS

    def __init__(self):
        for name in REASONS:
            setattr(self, name, 0)

    def values(self) -> tuple:
        return tuple(getattr(self, name) for name in REASONS)

    def wire(self) -> tuple:
        """The counts as sent (u32): a flood of 2^32 datagrams saturates, never breaks
        the packing."""
        return tuple(min(getattr(self, name), 0xFFFFFFFF) for name in REASONS)

    def add(self, other: "Counters") -> None:
        for name in REASONS:
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def as_dict(self) -> dict:
        return dict(zip(REASONS, self.values()))


class SeqFilter:
    """Accepts strictly increasing sequence numbers; counts the others."""

    def __init__(self, counters: Counters):
        self.last = 0                    # sequence numbers start at 1 in every session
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


def link_cost_us(periods: int = 20000, repeat: int = 5) -> float:
    """What authentication costs one period of the loop [us]: READ, SAMPLE and WRITE each
    sealed and unsealed (both sides' work), best of ``repeat`` runs of ``periods``."""
    key, session, best = bytes(32), 1, math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        for seq in range(1, periods + 1):
            unseal(key, seal(key, READ, session, seq), session)
            unseal(key, seal(key, SAMPLE, session, seq, seq, 0, 2118, 0, ARMED, 2048,
                             0, 0, 0, 0, 0), session)
            unseal(key, seal(key, WRITE, session, seq, 2100), session)
        best = min(best, (time.perf_counter() - t) / periods * 1e6)
    return best


# ---- the key file --------------------------------------------------------------

def _key_rule() -> str:
    lo, hi = KEY_BYTES
    return (f"a key file holds {lo} to {hi} random bytes as hex digits ({2 * lo} to {2 * hi}) "
            "and is owned and readable by the user who runs the command only (mode 0600)")


def load_key(path, missing: str | None = None) -> bytes:
    """The shared key in the file ``path``; raises ValueError naming the path and the rule
    when the file is missing (``missing``: what to do then), not a regular file, owned by
    another user than the one running (as ssh refuses), readable or writable by group or
    others, empty, larger than a key file can be, not hex, or
    shorter than 16 bytes."""
    path = str(path)
    limit = 4 * KEY_BYTES[1] + 16        # the hex digits of the longest key, and some blanks
    try:                                 # O_NONBLOCK: a FIFO must not hang us before fstat
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise InvalidValueError(f"key file {path!r} does not exist: "
                         + (missing or f"create one ({_key_rule()})")) from None
    except OSError as exc:
        raise InvalidValueError(f"key file {path!r} cannot be read ({exc.strerror}): "
                         f"{_key_rule()}") from None
    try:
        st = os.fstat(fd)                # of the file read, not of a name that may change
        if not stat.S_ISREG(st.st_mode):
            raise InvalidValueError(f"key file {path!r} is not a regular file: {_key_rule()}")
        # As ssh: a key someone else owns is someone else's, whatever its mode says.
        if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
            raise InvalidValueError(f"key file {path!r} is owned by uid {st.st_uid}, not by the "
                                    f"user running this (uid {os.geteuid()}): {_key_rule()}; "
                                    "copy it to a file of your own (mode 0600)")
        if st.st_mode & 0o077:
            raise InvalidValueError(f"key file {path!r} is open to group or others (mode "
                             f"{stat.S_IMODE(st.st_mode):04o}): {_key_rule()}; "
                             f"chmod 600 {path}")
        text = os.read(fd, limit + 1)
    finally:
        os.close(fd)
    if len(text) > limit:
        raise InvalidValueError(f"key file {path!r} is larger than a key file can be ({limit} bytes): "
                         f"{_key_rule()}")
    text = b"".join(text.split())
    if not text:
        raise InvalidValueError(f"key file {path!r} is empty: {_key_rule()}")
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        raise InvalidValueError(f"key file {path!r} does not hold hex digits: {_key_rule()}") from None
    if not KEY_BYTES[0] <= len(key) <= KEY_BYTES[1]:
        raise InvalidValueError(f"key file {path!r} holds a key of {len(key)} bytes: {_key_rule()}")
    return key


def create_key(path) -> bool:
    """Create the key file ``path`` with 32 random bytes as hex, mode 0600, unless it
    exists (its parent is made if needed); True when created.

    Atomic: the key is written to a private temporary file beside it, which is then
    linked to ``path`` (refused if ``path`` appeared meanwhile), so no one ever reads a
    partial key and an existing key is never replaced.
    """
    path = Path(path)
    if path.exists():
        return False
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")   # mode 0600
    except OSError as exc:
        raise InvalidValueError(f"key file {str(path)!r} cannot be created ({exc.strerror}): choose "
                         "a writable path with --key-file") from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(NEW_KEY_BYTES) + "\n")
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        return True
    finally:
        os.unlink(tmp)


def is_loopback(host: str) -> bool:
    """True when every IPv4 address ``host`` names is a loopback one; ValueError when it
    cannot be resolved."""
    if not isinstance(host, str) or not host:
        return False                     # "" binds every interface
    try:
        infos = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise InvalidValueError(f"host={host!r} is not allowed: it cannot be resolved "
                         f"({exc})") from None
    return all(ipaddress.ip_address(info[4][0]).is_loopback for info in infos)


def check_key(key) -> None:
    """Raise ValueError unless ``key`` is a shared key: bytes, 16 to 64 of them."""
    if not isinstance(key, bytes) or not KEY_BYTES[0] <= len(key) <= KEY_BYTES[1]:
        raise InvalidValueError(f"key of {len(key) if isinstance(key, bytes) else type(key).__name__}"
                         f" is not allowed: bytes, {KEY_BYTES[0]} to {KEY_BYTES[1]} of them "
                         "(cartpole.hil.protocol.load_key)")


if __name__ == "__main__":
    print(f"sealing and unsealing READ, SAMPLE and WRITE: {link_cost_us():.1f} us per period")
