"""``sim``: the rig physics in-process, on the run's clock (real or virtual).

Behaves like the hardware: the pole and cart are sampled at the read instant
plus jitter, quantized by the encoders; a command written during one period
reaches the DAC at the next sample (one-sample computation delay), or
``extra_delay_samples`` samples later still (a slower DAQ, a study of the delay's effect).

The operator lets go of the placed pole when the amplifier is enabled: the
physics start at :meth:`SimRig.arm`, so a run's outcome does not depend on how
long the master took to start (loading the FMU, homing) before it armed.
"""
from __future__ import annotations

import collections
import random

from plant.rig import Encoders, RigParams, RigPhysics, dac_volts, jitter, zero_code

from cartpole.hil.faults import FAULTS, SIM_FAULTS, FaultInjector, check_faults
from cartpole.hil.rig import Rig, RigSample
from cartpole.hil.rigfile import load_rig_file
from cartpole.errors import InvalidValueError, RunError

__all__ = ["SimRig", "FAULTS", "MAX_NOISE_COUNTS", "MAX_EXTRA_DELAY_SAMPLES", "check_faults",
           "check_url", "open_rig"]

MAX_NOISE_COUNTS = 1000
# A command held back this many samples beyond the DAQ's one: far past the pole's time constant
# (~0.2 s) at any loop rate the master runs, so no study needs more.
MAX_EXTRA_DELAY_SAMPLES = 100


class SimRig(Rig):
    """The rig physics as a Rig.

    Parameters
    ----------
    clock : RealClock or VirtualClock
    params : plant.rig.RigParams
        The rig as calibrated: what the master knows (``self.params``) and what the
        encoders and the DAC are.
    physics_params : plant.rig.RigParams, optional
        The rig as it really is, where it differs from ``params`` (masses, pole
        length, friction: a rig variant of :mod:`cartpole.studies.rig_study`);
        default ``params``.
    noise_counts : int
        Encoder noise: each reading of each encoder is off by a whole number of
        counts drawn uniformly from ``-noise_counts .. noise_counts`` (0: none).
    placed : tuple of 4 floats, optional
        Where the operator holds the pole (and cart) after homing and lets go
        at arming, e.g. near upright for a catch; default: hanging at rest.
    seed : int
        Seed of the sample jitter.
    extra_delay_samples : int
        Samples of actuator delay beyond the DAQ's one (0, the default: a command written
        in one period reaches the DAC at the next sample; ``n``: ``n`` samples later).
    faults : dict, optional
        Fault injection at times of the run's clock [s], the names of
        :data:`FAULTS`: ``estop_at``, ``glitch_at`` (the pole counter jumps by
        500 counts), ``silent_at`` (no more samples), ``push_at`` with ``push``
        [m/s] (the cart is shoved), ``raise_at`` (``read`` raises, as a broken
        driver would). Checked by :func:`cartpole.hil.faults.check_faults`.
    """

    write_delay_samples = 1     # the code of the previous period reaches the DAC

    def __init__(self, clock, params: RigParams = RigParams(), placed=None, seed: int = 0,
                 faults: dict | None = None, physics_params: RigParams | None = None,
                 noise_counts: int = 0, extra_delay_samples: int = 0):
        if isinstance(noise_counts, bool) or not isinstance(noise_counts, int) or not (
                0 <= noise_counts <= MAX_NOISE_COUNTS):
            raise InvalidValueError(f"noise_counts={noise_counts!r} is not allowed: a whole "
                                    f"number of counts 0-{MAX_NOISE_COUNTS}")
        n = extra_delay_samples
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_EXTRA_DELAY_SAMPLES:
            raise InvalidValueError(f"extra_delay_samples={n!r} is not allowed: a whole number "
                                    f"of samples 0-{MAX_EXTRA_DELAY_SAMPLES}")
        self.extra_delay_samples = n
        self.clock = clock
        self.params = params
        self.noise_counts = noise_counts
        self.placed = placed
        self.faults = FaultInjector(check_faults(faults or {}, SIM_FAULTS))
        self._rng = random.Random(seed)
        # Its own stream: the noise leaves the jitter, and so the physics, as without it.
        self._noise_rng = random.Random(f"encoder noise {seed}")
        self.physics = RigPhysics(physics_params or params)
        self.encoders = Encoders(params)
        self._zero = zero_code(params)
        self._active = self._pending = self._zero
        # The commands on their way to the DAC beyond the one-sample delay, oldest first.
        self._delayed = collections.deque([self._zero] * n)
        self.opened = False

    def open(self):
        self.opened = True

    def close(self):
        self.opened = False

    def arm(self):
        if self.faults.estop:
            raise RunError("cannot arm: the emergency stop is pressed")
        ph = self.physics
        if not ph.armed:
            # The operator lets go now: the placed pole starts to move from here,
            # whatever time start-up took.
            if self.placed is not None:
                ph.x = list(self.placed)
            ph.t = max(ph.t, self.clock.now())
        ph.armed = True

    def disarm(self):
        self.physics.armed = False

    def home(self):
        self.encoders.home(self.physics.x)

    def _advance_to(self, t):
        ph = self.physics
        if t > ph.t:
            ph.volts = dac_volts(self._active, self.params)
            ph.advance(t - ph.t)

    def read(self):
        faults = self.faults
        now = self.clock.now()
        if faults.due("raise_at", now):
            # what a driver's own failure looks like: not one of ours
            raise RuntimeError(f"injected driver failure at t={now:.3f} s")
        if faults.due("silent_at", now):
            self._advance_to(now)
            return None
        t = max(self.physics.t, now + jitter(self._rng, self.params))
        self._advance_to(t)
        faults.at_sample(now, self.physics)
        # The command of the previous period reaches the DAC now (or, delayed further,
        # the one of extra_delay_samples periods before it).
        if self._delayed:
            self._delayed.append(self._pending)
            self._active = self._delayed.popleft()
        else:
            self._active = self._pending
        pole, cart = self.encoders.counts(self.physics.x)
        if self.noise_counts:
            n = self.noise_counts
            pole += self._noise_rng.randint(-n, n)
            cart += self._noise_rng.randint(-n, n)
        pole += faults.glitch
        theta, x = self.encoders.si(pole, cart)
        left, right = self.physics.limit_switches()
        return RigSample(t, pole, cart, theta, x, left, right, faults.estop, self.physics.armed)

    def write_code(self, code: int):
        self._pending = int(code)

    def hand(self, state=None, estop: bool | None = None) -> None:
        """The operator's hand, for ``cartpole rig-check``'s tests (no HIL run calls it):
        put the pole and cart at ``state`` (4 floats, as :attr:`RigPhysics.x`) now, press
        (True) or release the emergency stop."""
        if state is not None:
            self._advance_to(self.clock.now())
            self.physics.x = [float(v) for v in state]
        if estop is not None:
            self.faults.estop = bool(estop)

    def zero_output(self):
        self._pending = self._active = self._zero
        # nothing still on its way may reach the DAC after a zeroing
        self._delayed = collections.deque([self._zero] * self.extra_delay_samples)


def _rig_file(url: str):
    """The rig file of ``sim:RIGFILE`` (None for ``sim``); raises ValueError naming it."""
    if url == "sim":
        return None
    if not isinstance(url, str) or not url.startswith("sim:") or url == "sim:":
        raise InvalidValueError(f"rig={url!r} is not allowed: the in-process backend is 'sim' "
                                "(the calibrated IP02) or 'sim:RIGFILE' (calibrated from a "
                                "rig file)")
    return load_rig_file(url[len("sim:"):])


def check_url(url: str) -> None:
    """Raise ValueError unless ``url`` is ``sim`` or ``sim:RIGFILE`` with a valid rig file."""
    _rig_file(url)


def open_rig(url: str, clock=None, **options) -> SimRig:
    """The sim rig of ``sim`` or ``sim:RIGFILE``: the file's calibration (``params``) is what
    the master knows and, unless ``physics_params`` says otherwise, the physics."""
    rig = _rig_file(url)
    if clock is None:
        raise InvalidValueError("the sim rig needs the run's clock")
    if rig is not None:
        options.setdefault("params", rig.params)
    return SimRig(clock, **options)
