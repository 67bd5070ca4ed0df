"""``sim``: the rig physics in-process, on the run's clock (real or virtual).

Behaves like the hardware: the pole and cart are sampled at the read instant
plus jitter, quantized by the encoders; a command written during one period
reaches the DAC at the next sample (one-sample computation delay).
"""
from __future__ import annotations

import random

from plant.rig import Encoders, RigParams, RigPhysics, dac_volts, jitter, zero_code

from ..rig import Rig, RigSample


class SimRig(Rig):
    """The rig physics as a Rig.

    Parameters
    ----------
    clock : RealClock or VirtualClock
    params : plant.rig.RigParams
    placed : tuple of 4 floats, optional
        Where the operator puts the pole (and cart) after homing, e.g. near
        upright for a catch; default: hanging at rest.
    seed : int
        Seed of the sample jitter.
    faults : dict, optional
        Fault injection at times of the run [s]: ``estop_at``, ``glitch_at``
        (the pole counter jumps by 500 counts), ``silent_at`` (no more samples),
        ``push_at`` with ``push`` [m/s] (the cart is shoved), ``raise_at``
        (``read`` raises, as a broken driver would).
    """

    def __init__(self, clock, params: RigParams = RigParams(), placed=None, seed: int = 0,
                 faults: dict | None = None):
        self.clock = clock
        self.params = params
        self.placed = placed
        self.faults = dict(faults or {})
        self._rng = random.Random(seed)
        self.physics = RigPhysics(params)
        self.encoders = Encoders(params)
        self._zero = zero_code(params)
        self._active = self._pending = self._zero
        self._estop = False
        self._glitch = 0
        self.opened = False

    def open(self):
        self.opened = True

    def close(self):
        self.opened = False

    def arm(self):
        if self._estop:
            raise RuntimeError("cannot arm: the emergency stop is pressed")
        self.physics.armed = True

    def disarm(self):
        self.physics.armed = False

    def home(self):
        self.encoders.home(self.physics.x)
        if self.placed is not None:
            self.physics.x = list(self.placed)

    def _advance_to(self, t):
        ph = self.physics
        if t > ph.t:
            ph.volts = dac_volts(self._active, self.params)
            ph.advance(t - ph.t)

    def read(self):
        f = self.faults
        now = self.clock.now()
        if "raise_at" in f and now >= f["raise_at"]:
            raise RuntimeError(f"injected driver failure at t={now:.3f} s")
        if "silent_at" in f and now >= f["silent_at"]:
            self._advance_to(now)
            return None
        t = max(self.physics.t, now + jitter(self._rng, self.params))
        self._advance_to(t)
        if "estop_at" in f and now >= f["estop_at"]:
            self._estop = True
            self.physics.armed = False
        if "push_at" in f and now >= f["push_at"]:
            self.physics.x[3] += f.pop("push")
            f.pop("push_at")
        if "glitch_at" in f and now >= f["glitch_at"]:
            self._glitch = 500
            f.pop("glitch_at")
        # The command of the previous period reaches the DAC now.
        self._active = self._pending
        pole, cart = self.encoders.counts(self.physics.x)
        pole += self._glitch
        theta, x = self.encoders.si(pole, cart)
        left, right = self.physics.limit_switches()
        return RigSample(t, pole, cart, theta, x, left, right, self._estop, self.physics.armed)

    def write_code(self, code: int):
        self._pending = int(code)

    def zero_output(self):
        self._pending = self._active = self._zero


def open_rig(url: str, clock=None, **options) -> SimRig:
    if url != "sim":
        raise ValueError(f"rig={url!r} is not allowed: the in-process backend is just 'sim'")
    if clock is None:
        raise ValueError("the sim rig needs the run's clock")
    return SimRig(clock, **options)
