"""The DAQ link under attack: sessions, authentication, and what a third party cannot do.

The unit tests hand datagrams to ``RigNode.handle`` directly (no real time); the
master's side runs ``UdpRig`` against an in-process node serving in a thread. The
last test is issue 11's guarantee: a UDP catch against the emulator process while a
third party sends everything it can, and the rig does nothing the master did not ask.
"""
import io
import json
import math
import random
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from cartpole.hil import node as N
from cartpole.hil import protocol as P
from cartpole.hil.master import HilConfig, attack_note, read_log, run_hil
from cartpole.hil.rig import RealClock
from cartpole.hil.rigs.udp import UdpRig
from plant.rig import zero_code

ROOT = Path(__file__).resolve().parents[2]
KEY = bytes(range(100, 132))
ATTACK_CODE = 4000                       # what the attacker wrote: 9.5 V


# ---- what an attacker without the key can send ----------------------------------

def v1(kind, seq, *fields):
    """A datagram of protocol version 1 (CRC-32, no MAC): what the issue's attacker sent."""
    payloads = {1: "<", 3: "<H2x", 4: "<B3x"}
    body = struct.pack("<4sBBHIQ", b"CPRG", 1, kind, 0, seq & 0xFFFFFFFF, 0)
    body += struct.pack(payloads[kind], *fields)
    return body + struct.pack("<I", zlib.crc32(body))


def forged(kind, session, seq, *fields):
    """A well-formed version-2 datagram with a MAC under a key that is not the shared one."""
    return P.seal(b"not the key, not the key, nope!!", kind, session, seq, *fields)


def attacks(session, seq=1):
    """One round of the issue's attacks on the node: WRITE 4000, ARM, CONTROL, a huge
    sequence number, old-protocol and forged new-protocol datagrams."""
    out = [v1(P.WRITE, seq, ATTACK_CODE), v1(P.CONTROL, seq, P.ARM),
           v1(P.CONTROL, seq + 1, P.HOME), v1(P.WRITE, 0xFFFFFFFF, ATTACK_CODE),
           v1(P.CONTROL, 0xFFFFFFFF, P.ARM), v1(P.READ, 0xFFFFFFFF)]
    for s in (session, 0, 1):
        out += [forged(P.WRITE, s, seq, ATTACK_CODE), forged(P.CONTROL, s, seq, P.ARM),
                forged(P.CONTROL, s, 2 ** 64 - 1, P.ARM), forged(P.WRITE, s, 2 ** 64 - 1, 4095),
                forged(P.READ, s, 2 ** 64 - 1), forged(P.CONTROL, s, seq, P.HOME)]
    return out


class Client:
    """A bare master: one UDP socket (one address) talking to an in-process RigNode by
    handing it datagrams; replies come back on the socket."""

    def __init__(self, node, key=KEY):
        self.node, self.secret = node, key
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = self.sock.getsockname()
        self.seq = {}
        self.session, self.key = 0, None
        self.sent = []                   # every datagram, for replays

    def reply(self):
        # loopback delivers within the node's sendto: no reply now is no reply
        if select.select([self.sock], [], [], 0.005)[0]:
            return self.sock.recv(2048)
        return None

    def hand(self, data, addr=None):
        """``data`` to the node as if from ``addr`` (default: this client's)."""
        self.node.handle(data, self.addr if addr is None else addr)
        return self.reply()

    def hello(self):
        """The handshake; WELCOME's result (0: a session offered, now held by this client)."""
        nonce = P.secrets.token_bytes(P.NONCE_SIZE)
        hello = P.hello_key(self.secret)
        got = self.hand(P.seal(hello, P.HELLO, 0, 0, nonce))
        if got is None:
            return None
        kind, session = P.peek(got)
        _, _, _, (echo, theirs, result) = P.unseal(hello, got, session)
        assert kind == P.WELCOME and echo == nonce
        if result == 0:
            self.session = session
            self.key = P.session_key(self.secret, nonce, theirs, session)
            self.seq = {}
        return result

    def datagram(self, kind, *fields, seq=None):
        if seq is None:
            seq = self.seq[kind] = self.seq.get(kind, 0) + 1
        data = P.seal(self.key, kind, self.session, seq, *fields)
        self.sent.append(data)
        return data

    def send(self, kind, *fields, seq=None):
        """One authenticated datagram; the node's reply, unsealed, or None."""
        got = self.hand(self.datagram(kind, *fields, seq=seq))
        return None if got is None else P.unseal(self.key, got, self.session)

    def control(self, op, seq=None):
        kind, _, _, (echo, got_op, result, *_) = self.send(P.CONTROL, op, seq=seq)
        assert kind == P.ACK and got_op == op
        return result

    def close(self):
        self.sock.close()


@pytest.fixture
def node():
    n = N.RigNode(port=0, key=KEY, place_deg=6.0, priority="normal")
    n.log = io.StringIO()
    yield n
    n.sock.close()


def armed_session(node):
    """A master with a session, homed, armed, code 2100 written and applied."""
    a = Client(node)
    assert a.hello() == 0
    assert a.control(P.HOME) == 0 and a.control(P.ARM) == 0
    a.send(P.WRITE, 2100)
    a.send(P.READ)
    assert node.active == 2100 and node.physics.armed
    return a


def state(node):
    """What the rig does and what could block its master."""
    return (node.physics.armed, node.active, node.pending, node.peer, node.session,
            node.reads.last, node.writes.last, node.controls.last)


# ---- the datagrams ----------------------------------------------------------------

def test_seal_unseal_roundtrip_and_rejections():
    data = P.seal(KEY, P.SAMPLE, 77, 7, 6, 123, -5, 9, P.ARMED, 2047, 0, 1, 2, 3, 4, t_ns=42)
    assert len(data) == 96
    assert P.unseal(KEY, data, 77) == (P.SAMPLE, 7, 42, (6, 123, -5, 9, P.ARMED, 2047,
                                                         0, 1, 2, 3, 4))
    for bad, why in ((data[:10], "short"), (b"XXXX" + data[4:], "magic"),
                     (data[:4] + b"\x01" + data[5:], "version"),
                     (data[:5] + b"\x09" + data[6:], "unknown kind"), (data + b"\0", "size")):
        with pytest.raises(P.ProtocolError, match=why):
            P.unseal(KEY, bad, 77)
    flipped = [data[:i] + bytes([data[i] ^ 1]) + data[i + 1:] for i in range(len(data))]
    for bad in flipped:                  # every bit of the seq, fields and MAC is covered
        with pytest.raises((P.AuthenticationError, P.ProtocolError)):
            P.unseal(KEY, bad, 77)
    with pytest.raises(P.AuthenticationError, match="session"):
        P.unseal(KEY, data, 78)
    with pytest.raises(P.AuthenticationError, match="MAC"):
        P.unseal(bytes(32), data, 77)


def test_the_link_cost_is_that_of_the_three_datagrams_of_a_period(monkeypatch):
    # What it costs is docs/reference/protocol.md's figure, from `python -m cartpole.hil.protocol`, not a
    # timed test: the bound of 50 us this test held failed at 55 us beside six other test
    # sessions on this 2-core machine (7.6 us quiet).
    kinds = []
    real = P.unseal

    def unseal(key, data, session):
        kinds.append(P.peek(data)[0])
        return real(key, data, session)

    monkeypatch.setattr(P, "unseal", unseal)
    cost = P.link_cost_us(periods=10, repeat=2)
    assert math.isfinite(cost) and cost > 0
    assert kinds == [P.READ, P.SAMPLE, P.WRITE] * 20     # sealed, then authenticated


def test_session_keys_differ_with_every_nonce_and_session():
    n1, n2 = bytes(16), bytes([1]) + bytes(15)
    keys = {P.session_key(KEY, a, b, s) for a in (n1, n2) for b in (n1, n2) for s in (1, 2)}
    assert len(keys) == 8 and P.hello_key(KEY) not in keys
    assert P.session_key(KEY, n1, n2, 1) != P.session_key(bytes(32), n1, n2, 1)


# ---- the node, one attack at a time -------------------------------------------------

def test_write_arm_control_from_another_address_change_nothing(node):
    a = armed_session(node)
    b = Client(node, key=bytes(32))      # a third process: its own socket, no key
    try:
        before = state(node)
        sent = attacks(node.session)
        for data in sent:
            assert b.hand(data) is None  # no answer at all
        assert state(node) == before
        assert node.counters.foreign == len(sent)
        a.send(P.READ)
        assert node.active == 2100       # the master's code, not the attacker's
        # Disarmed by its master, the rig stays disarmed whatever the attacker sends.
        assert a.control(P.DISARM) == 0
        for data in sent:
            b.hand(data)
        a.send(P.READ)
        assert not node.physics.armed and node.active == zero_code(node.params)
        assert node.counters.foreign == 2 * len(sent)
        assert node.counters.unauthenticated == node.counters.stale == 0
    finally:
        a.close()
        b.close()


def test_datagrams_forged_with_the_masters_address_fail_their_mac(node):
    """Spoofing the master's source needs root; the node then still needs the MAC."""
    a = armed_session(node)
    try:
        before = state(node)
        sent = attacks(node.session)
        for data in sent:
            assert a.hand(data) is None
        assert state(node) == before
        c = node.counters
        v2 = [d for d in sent if d[4] == P.VERSION]
        assert c.unauthenticated == len(v2) and c.malformed == len(sent) - len(v2)
    finally:
        a.close()


def test_a_huge_sequence_number_cannot_jam_the_link(node):
    a = armed_session(node)
    try:
        for data in (v1(P.READ, 0xFFFFFFFF), v1(P.WRITE, 0xFFFFFFFF, 5),
                     forged(P.READ, node.session, 2 ** 64 - 1),
                     forged(P.WRITE, node.session, 2 ** 64 - 1, 5)):
            a.hand(data)                              # from the master's own address
            a.hand(data, ("127.0.0.1", 9))            # and from elsewhere
        # The master's next datagrams, with their ordinary sequence numbers, are obeyed.
        kind, _, _, (echo, *_) = a.send(P.READ)
        assert kind == P.SAMPLE and echo == a.seq[P.READ]
        a.send(P.WRITE, 2200)
        a.send(P.READ)
        assert node.active == 2200 and node.counters.stale == 0
    finally:
        a.close()


def test_a_replayed_zero_is_not_obeyed_and_a_disarm_always_is(node):
    a = armed_session(node)
    try:
        # The master's own ZERO, captured and replayed after each of its WRITEs, as an
        # attacker spoofing its address would: the rig keeps the master's codes.
        assert a.control(P.ZERO) == 0
        zero = a.sent[-1]
        for code in (2150, 2250, 2350):
            a.send(P.WRITE, code)
            assert a.hand(zero) is None                # no ACK: nothing done
            a.send(P.READ)
            assert node.active == code and node.physics.armed
        assert node.counters.duplicate == 3               # the last control, again
        # A DISARM is obeyed whatever the sequence state, even replayed (counted all the
        # same): it can only make the rig safe, and the master sees the rig disarmed.
        node.controls.last = node.writes.last = node.reads.last = 2 ** 64 - 1
        assert a.control(P.DISARM) == 0
        assert not node.physics.armed and node.pending == node.active == zero_code(node.params)
        arm = next(d for d in a.sent if P.unseal(a.key, d, a.session)[3] == (P.ARM,))
        assert a.hand(arm) is None and not node.physics.armed     # a replayed ARM is not
        assert a.hand(a.sent[-1]) is not None and not node.physics.armed
        assert node.counters.stale == 3 and node.counters.duplicate == 3
    finally:
        a.close()


def test_a_replayed_hello_gets_no_answer_and_is_counted(node):
    b = Client(node)
    nonce = bytes(range(16))
    hello = P.seal(P.hello_key(KEY), P.HELLO, 0, 0, nonce)
    try:
        assert P.peek(b.hand(hello))[0] == P.WELCOME      # the first time: an offer
        for _ in range(5):                                 # replayed: nothing, counted
            assert b.hand(hello) is None
            assert b.hand(hello, ("127.0.0.1", 9)) is None
        assert node.counters.stale == 10 and len(node.offers) == 1
    finally:
        b.close()


def test_hellos_while_armed_are_refused_counted_and_said_once(node):
    a = armed_session(node)
    b = Client(node)
    try:
        assert [b.hello() for _ in range(20)] == [1] * 20
        assert node.counters.foreign == 20
        assert node.log.getvalue().count("refused a session") == 1
    finally:
        a.close()
        b.close()


def test_counts_beyond_32_bits_saturate_and_codes_beyond_the_dac_are_refused(node):
    a = armed_session(node)
    try:
        node.counters.foreign = 2 ** 40  # a long flood
        kind, _, _, fields = a.send(P.READ)
        assert kind == P.SAMPLE and fields[6 + P.REASONS.index("foreign")] == 0xFFFFFFFF
        a.send(P.WRITE, node.params.dac_levels + 1)
        a.send(P.READ)
        assert node.active == 2100 and node.counters.malformed == 1
    finally:
        a.close()


@settings(max_examples=300, deadline=None)
@given(data=st.one_of(
    st.binary(max_size=200),
    st.builds(lambda kind, session, seq, payload: struct.pack(
        "<4sBBHQQQ", b"CPRG", P.VERSION, kind, 0, session, seq, 0) + payload,
        st.sampled_from(list(P.PAYLOADS)), st.integers(0, 2 ** 64 - 1),
        st.integers(0, 2 ** 64 - 1), st.binary(min_size=16, max_size=80))),
    from_master=st.booleans())
def test_fuzz_changes_nothing_and_is_counted(data, from_master):
    n = N.RigNode(port=0, key=KEY, place_deg=6.0, priority="normal")
    a = armed_session(n)
    try:
        before, counted = state(n), sum(n.counters.values())
        a.hand(data, None if from_master else ("127.0.0.1", 9))
        assert state(n) == before
        assert sum(n.counters.values()) == counted + 1
        if not from_master:              # unread, but for a HELLO, whose MAC is checked
            hello = data[:6] == P.MAGIC + bytes([P.VERSION, P.HELLO]) and len(data) == \
                P.SIZES[P.HELLO]
            assert (n.counters.unauthenticated if hello else n.counters.foreign) == 1
    finally:
        a.close()
        n.sock.close()


def test_a_replay_from_an_earlier_session_fails_the_mac(node):
    a = armed_session(node)
    try:
        a.send(P.WRITE, ATTACK_CODE)     # the old session's master did write this code
        old = list(a.sent)
        assert a.control(P.DISARM) == 0
        assert a.hello() == 0            # a new session, same address and port
        assert a.control(P.HOME) == 0 and node.sessions == 2
        assert a.control(P.ARM) == 0
        a.send(P.WRITE, 2100)
        before = state(node)
        for data in old:                 # replayed as from the master itself
            assert a.hand(data) is None
        assert state(node) == before
        assert node.counters.unauthenticated == len(old)
        a.send(P.READ)
        assert node.active == 2100
    finally:
        a.close()


def test_no_one_takes_over_a_session_the_master_keeps_armed(node):
    a = armed_session(node)
    b = Client(node)                     # another master, even one holding the key
    try:
        hello = P.seal(P.hello_key(KEY), P.HELLO, 0, 0, bytes(16))
        assert b.hello() == 1            # refused: nothing reset
        assert node.peer == a.addr and node.physics.armed
        assert "refused a session" in node.log.getvalue()
        # A HELLO without the key gets no answer, whatever the rig's state.
        assert Client(node, key=bytes(32)).hello() is None
        assert node.counters.unauthenticated == 1
        # The master falls silent: the node disarms itself after 100 ms ...
        node.last_write = node.now()
        assert not node.watchdog()
        node.last_write = node.now() - 2 * P.NODE_WATCHDOG_S
        assert node.watchdog() and not node.physics.armed
        # ... and takes a new master's HELLO, but starts its session only once that
        # master has used the new key: a replayed HELLO opens nothing.
        replayer = Client(node, key=bytes(32))
        assert b.hello() == 0 and node.peer == a.addr
        # replayed while b connects: a WELCOME of no use to the replayer, b's offer kept
        assert P.peek(replayer.hand(hello))[0] == P.WELCOME
        replayer.close()
        assert node.peer == a.addr and node.sessions == 1
        node.physics.x[2] = 0.25         # the last run left the cart here
        assert b.control(P.HOME) == 0
        assert node.peer == b.addr and node.sessions == 2
        assert node.counters.as_dict() == dict.fromkeys(P.REASONS, 0)
        assert node.physics.x == pytest.approx([-math.pi, 0.0, 0.0, 0.0])
        # The old master is foreign now, key or not.
        assert a.send(P.READ) is None and node.counters.foreign == 1
    finally:
        a.close()
        b.close()


def test_the_emulator_serves_session_after_session():
    node = N.RigNode(port=0, key=KEY, place_deg=6.0, faults={"glitch_at": 0.0})
    a, b = Client(node), Client(node)
    try:
        assert a.hello() == 0 and a.control(P.HOME) == 0
        assert node.physics.x[0] == pytest.approx(-math.pi)       # hanging until armed
        assert a.control(P.ARM) == 0
        assert node.physics.x[0] == pytest.approx(math.radians(6.0))   # let go at arming
        kind, _, _, (echo, _, pole, _, status, *_) = a.send(P.READ)
        assert kind == P.SAMPLE and status & P.ARMED and pole >= 500      # the glitch fired
        a.send(P.WRITE, 3000)
        a.seq[P.WRITE] -= 1
        a.send(P.WRITE, 3000)                                      # duplicate: counted
        a.seq[P.WRITE] -= 2
        a.send(P.WRITE, 3000)                                      # stale: counted
        kind, _, _, fields = a.send(P.READ)
        assert dict(zip(P.REASONS, fields[6:])) == {                # carried to the master
            "malformed": 0, "unauthenticated": 0, "foreign": 0, "stale": 1, "duplicate": 1}
        assert a.control(P.DISARM) == 0
        # The second master's session: a fresh rig, fresh counters and sequences.
        assert b.hello() == 0 and b.control(P.HOME) == 0
        assert node.counters.as_dict() == dict.fromkeys(P.REASONS, 0)
        assert node.all_rejected()["duplicate"] == 1
        assert not node.physics.armed and node.pending == node.active == zero_code(node.params)
        assert b.control(P.ARM) == 0
        kind, _, _, (echo, _, pole, cart, status, *_) = b.send(P.READ)
        assert kind == P.SAMPLE and echo == b.seq[P.READ] and cart == 0
        assert pole >= 500                                         # its glitch fires again
        assert node.sessions == 2
    finally:
        a.close()
        b.close()
        node.sock.close()


# ---- the master's side -----------------------------------------------------------

@pytest.fixture
def served():
    """A RigNode serving in a thread (for UdpRig's handshake); yields it."""
    n = N.RigNode(port=0, key=KEY, place_deg=6.0, priority="normal")
    t = threading.Thread(target=n.serve, args=(30.0, io.StringIO()), daemon=True)
    t.start()
    yield n
    n.stop()
    t.join(5)
    assert not t.is_alive()


def test_forged_samples_to_the_master_are_dropped_and_counted(served):
    rig = UdpRig("127.0.0.1", served.port, KEY, timeout=0.2)
    third = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rig.open()
        rig.home()
        rig.arm()
        me = rig.sock.getsockname()
        echo = rig.seq[P.READ] + 1       # the READ the next read() sends
        # pole +20 counts per ms, what the forger sent, from the node's own
        # address (a spoofed source: through the node's socket) and from a third party
        for data in (forged(P.SAMPLE, rig.session, 2 ** 40, echo, 0, 2000, 0, 1, 2048,
                            0, 0, 0, 0, 0),
                     P.seal(KEY, P.SAMPLE, rig.session, 2 ** 40, echo, 0, 2000, 0, 1, 2048,
                            0, 0, 0, 0, 0),             # the shared key, not the session's
                     v1(P.READ, 5)):
            served.sock.sendto(data, me)
        third.sendto(P.seal(rig._key, P.SAMPLE, rig.session, 2 ** 40, echo, 0, 2000, 0, 1, 2048,
                            0, 0, 0, 0, 0), me)       # even with the session's key: foreign
        time.sleep(0.05)
        sample = rig.read()
        # the node's own sample: the pole just let go 6 degrees off upright
        assert sample is not None and sample.armed and sample.pole_counts != 2000
        assert math.degrees(sample.theta) == pytest.approx(6.0, abs=1.0)
        got = rig.counters()["master_rejected"]
        got.pop("stale")                 # a slow first WELCOME, answered again, is stale
        assert got == {"malformed": 1, "unauthenticated": 2, "foreign": 1, "duplicate": 0}
    finally:
        third.close()
        rig.close()


def test_answers_the_master_does_not_wait_for_are_counted(served):
    rig = UdpRig("127.0.0.1", served.port, KEY, timeout=0.2)
    try:
        rig.open()
        rig.home()
        before = rig.counters()["master_rejected"]["stale"]
        # the node's ACK of an old control, in the session's key, while the master reads
        served.sock.sendto(P.seal(rig._key, P.ACK, rig.session, 2 ** 40, 1, P.HOME, 0,
                                  *([0] * len(P.REASONS))), rig.sock.getsockname())
        time.sleep(0.05)
        assert rig.read() is not None
        assert rig.counters()["master_rejected"]["stale"] == before + 1
    finally:
        rig.close()


def test_the_summary_holds_the_nodes_own_count_of_rejections(served):
    """The issue: ``node_rejected`` stayed 0 while the node counted 51,186."""
    rig = UdpRig("127.0.0.1", served.port, KEY, timeout=0.2)
    third = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rig.open()
        rig.home()
        rig.arm()
        assert rig.read() is not None
        sent = attacks(rig.session) * 10
        for i, data in enumerate(sent):
            third.sendto(data, ("127.0.0.1", served.port))
            if i % 10 == 9:
                time.sleep(0.002)        # a burst would overflow the socket's buffer
        rig.sock.sendto(P.seal(P.hello_key(bytes(32)), P.HELLO, 0, 0, bytes(16)), rig.peer)
        time.sleep(0.2)                  # no READ meanwhile: only the last ACK tells
        rig.zero_output()
        rig.disarm()
        node = rig.counters()["node_rejected"]
        assert node == served.counters.as_dict()
        assert node["foreign"] == len(sent) and node["unauthenticated"] == 1
        note = attack_note(rig.counters())
        assert note == (f"; the node rejected {len(sent) + 1} datagrams: {len(sent)} from "
                        "other sources and 1 that failed authentication")
    finally:
        third.close()
        rig.close()


def test_a_master_without_the_right_key_gets_no_session(served):
    rig = UdpRig("127.0.0.1", served.port, bytes(32), timeout=0.2)
    with pytest.raises(RuntimeError, match="did not answer the session handshake: .* same key"):
        rig.open()
    assert rig.sock is None
    assert served.counters.unauthenticated == 3        # its three HELLOs


def test_attack_note_says_nothing_without_an_attack():
    quiet = dict.fromkeys(P.REASONS, 0)
    assert attack_note({"node_rejected": quiet, "master_rejected": quiet}) == ""
    assert attack_note(None) == ""
    assert attack_note({"node_rejected": {**quiet, "stale": 4, "duplicate": 2},
                        "master_rejected": {**quiet, "foreign": 3}}) == (
        "; the master rejected 3 datagrams: 3 from other sources and 0 that failed "
        "authentication")


# ---- the guarantee: a UDP catch under attack ----------------------------------------

NODE = """
import signal, sys
from cartpole.hil import node as N
from cartpole.hil import protocol as P

# Started from a background job, a process inherits SIGINT ignored: the test's SIGINT must stop it.
signal.signal(signal.SIGINT, signal.default_int_handler)

class Node(N.RigNode):
    seen = set()
    def _sample(self, echo):
        data = super()._sample(echo)
        if self.active not in self.seen:         # every code that reached the DAC
            self.seen.add(self.active)
            print("applied", self.active, flush=True)
        return data
    def _reply(self, kind, *fields):
        if kind == P.SAMPLE:                     # every sample the node sent
            print("sent", fields[2], fields[3], flush=True)
        return super()._reply(kind, *fields)

node = Node(port=0, key=P.load_key(sys.argv[1]), place_deg=6.0, duration=60)
print("port", node.port, flush=True)
node.serve()
print("rejected", dict(node.all_rejected()), flush=True)
"""


class WatchedRig(UdpRig):
    """The master's rig, recording every code the master sends."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.codes = set()

    def write_code(self, code):
        self.codes.add(int(code))
        super().write_code(code)


def attacker_main():
    """A third process with its own socket. Waits for ``NODE_PORT MASTER_PORT SESSION`` on
    stdin (what a sniffer sees in the clear), then, until stdin closes, sends rounds of the
    issue's attacks to the node, forged HELLOs, fuzz, and forged SAMPLEs to the master;
    prints how many datagrams it sent to each."""
    rng = random.Random(11)
    node_port, master_port, session = map(int, sys.stdin.readline().split())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    node, master = ("127.0.0.1", node_port), ("127.0.0.1", master_port)
    sent = {"node": 0, "master": 0}
    k = 0
    while not select.select([sys.stdin], [], [], 0.01)[0]:       # until stdin closes
        k += 1
        to_node = attacks(session, seq=k) + [
            P.seal(P.hello_key(bytes(32)), P.HELLO, 0, 0, rng.randbytes(16)),
            rng.randbytes(rng.randrange(200))]
        for data in to_node:
            sock.sendto(data, node)
        sent["node"] += len(to_node)
        for seq in (k, 2 ** 64 - 1):     # pole +20 counts a round, as the forger
            sock.sendto(forged(P.SAMPLE, session, seq, seq, 0, 20 * k, 0, P.ARMED, 2048,
                               0, 0, 0, 0, 0), master)
            sent["master"] += 1
    print(json.dumps(sent), flush=True)


def attacked_catch(fmus, tmp_path):
    """A 4 s UDP catch at 200 Hz while :func:`attacker_main` attacks both ends; checks
    what the attack may not change; returns the summary, what the attacker sent and
    what the node printed."""
    tmp_path.mkdir()
    key_file = tmp_path / "rig.key"
    P.create_key(key_file)
    node = subprocess.Popen([sys.executable, "-c", NODE, str(key_file)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    third = subprocess.Popen(
        [sys.executable, "-c", f"import sys; sys.path[:0] = [{str(ROOT)!r}, "
         f"{str(Path(__file__).parent)!r}]; import test_link_attacks as t; t.attacker_main()"],
        cwd=tmp_path, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        port = int(node.stdout.readline().split()[1])
        rig = WatchedRig("127.0.0.1", port, P.load_key(key_file), timeout=0.8 / 200,
                         clock=RealClock())
        read, reads = rig.read, []

        def read_and_start_the_attack():
            reads.append(1)
            if len(reads) == 5:          # armed: the attack starts
                third.stdin.write(f"{port} {rig.sock.getsockname()[1]} {rig.session}\n")
                third.stdin.flush()
            return read()

        rig.read = read_and_start_the_attack
        cfg = HilConfig(rig=f"udp://127.0.0.1:{port}", controller=str(fmus[0]),
                        preset="catch", duration=4.0, rate=200.0,
                        # as before the bounds were in time (10 and 20 periods): timing under
                        # a flood is outside the threat model, this test checks integrity
                        max_silence=0.05, max_late_periods=20,
                        log=str(tmp_path / "log.csv"), plots=False,
                        key_file=str(key_file))
        s = run_hil(cfg, rig=rig)
    finally:
        sent = json.loads(third.communicate(timeout=20)[0] or "null")   # closes its stdin
        node.send_signal(signal.SIGINT)
        out, err = node.communicate(timeout=20)
    # The rig did what its master asked, and only that: every code that reached the DAC is
    # one the master sent (or the zero the node falls to), and every sample the loop used
    # is one the node sent (the forger's pole counts never reached the law).
    applied = {int(line.split()[1]) for line in out.splitlines() if line.startswith("applied")}
    assert applied and applied <= rig.codes | {zero_code(rig.params)}, (applied, rig.codes)
    assert ATTACK_CODE not in applied or ATTACK_CODE in rig.codes
    node_sent = {tuple(map(int, line.split()[1:])) for line in out.splitlines()
                 if line.startswith("sent")}
    cols = read_log(tmp_path / "log.csv", ("pole_counts", "cart_counts"))
    used = set(zip(map(int, cols["pole_counts"]), map(int, cols["cart_counts"])))
    assert used and used <= node_sent, sorted(used - node_sent)[:5]
    return s, sent, out


@pytest.mark.realtime
def test_a_third_party_changes_nothing_the_rig_does_during_a_udp_catch(fmus, tmp_path):
    # What the attacker does is checked on every attempt. That the catch balances as well
    # depends on the host's timing too (a flood or a stalled process, which the docs'
    # threat model leaves out: once in about 50 runs beside two CPU hogs here, the master
    # stalled 100 ms), so a catch that did not balance gets one more attempt, and the first
    # one's summary is in the failure message.
    first = None
    for attempt in (1, 2):
        s, sent, out = attacked_catch(fmus, tmp_path / f"attempt{attempt}")
        if s["duration_reached"] and s["balanced"]:
            break
        first = first or {k: s[k] for k in ("stop_reason", "overruns", "stale_samples",
                                            "lateness_us", "max_abs_x_m", "scheduling")}
    assert s["duration_reached"] and s["balanced"], (first, s["stop_reason"])
    # Both sides counted the attack, and the summary and the stop reason say so.
    assert sent["node"] > 1000 and sent["master"] > 100
    node_side, master_side = s["packets"]["node_rejected"], s["packets"]["master_rejected"]
    assert 0.5 * sent["node"] < node_side["foreign"] + node_side["unauthenticated"] <= sent["node"]
    assert node_side["malformed"] == node_side["stale"] == 0
    assert 0 < master_side["foreign"] <= sent["master"]
    assert master_side["unauthenticated"] == master_side["malformed"] == 0
    assert s["stop_reason"].startswith("duration reached; the node rejected ")
    assert "; the master rejected " in s["stop_reason"]
    last = (tmp_path / f"attempt{attempt}" / "log.csv").read_text().rstrip().splitlines()[-1]
    assert last == f"#,stop: {s['stop_reason']}"            # the log says it too
    # Over its life the node counted every datagram the attacker sent it.
    total = json.loads(out.splitlines()[-1].split(" ", 1)[1].replace("'", '"'))
    assert total["foreign"] + total["unauthenticated"] == sent["node"], (total, sent)
