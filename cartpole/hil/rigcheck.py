"""``cartpole rig-check``: the guided bring-up of a rig before its first HIL run.

Through the same :class:`~cartpole.hil.rig.Rig` as ``cartpole hil`` (any backend: ``sim``,
``sim:RIGFILE``, ``nidaqmx:RIGFILE``, ``comedi:RIGFILE``), with the operator's hand:

1. nothing pressed: no limit switch or e-stop reads on (a stuck switch stops the check);
2. the pole encoder: the pole hanging at rest, then turned one turn by hand in the positive
   sense: its counts per revolution and direction against the rig file;
3. the cart encoder: moved a measured distance to the right by hand: metres per count and
   direction;
4. each limit switch and the e-stop: pressed, seen on (and only it), released, seen off;
5. the pulse: the cart centred, the pole hanging, ``volts`` (small) on the output for
   ``pulse_s``; the cart must move right (else the motor is reversed: the output is zeroed
   at once and the check stops). The force per volt is fitted to the cart's position with
   the model ``m_eff dv/dt = F_per_V amp_gain V - F_coulomb - c v`` from rest, where
   ``m_eff`` is the cart's effective mass with the pole hanging (eq. (29) linearized at
   rest: ``1 / b2``) and ``F_coulomb`` the rig file's; ``c`` (the back-EMF and viscous
   damping) is fitted with it and reported.

What it finds different from the rig file is written back (:func:`update_rig_file`, comments
kept) only with the operator's yes or ``write=True``. The output is zeroed and the amplifier
disabled on every way out: a finished check, a failed one, an exception, Ctrl-C.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.model import drift_and_gain
from plant.rig import dac_code, dac_volts

from cartpole.errors import InvalidValueError, RunError
from cartpole.hil.protocol import DEFAULT_KEY_FILE, MISSING_KEY, load_key
from cartpole.hil.rig import RealClock, open_rig, rig_file_path, started
from cartpole.hil.rigfile import load_rig_file, update_rig_file
from cartpole.hil.rigs.sim import SimRig

__all__ = ["CheckConfig", "CheckFailed", "rig_check", "StdinOperator", "fit_pulse",
           "ROLES", "PRESS", "POLE_TOLERANCE", "CART_TOLERANCE", "MAX_VOLTS_SHARE"]

ROLES = {"limit_left": "the left limit switch", "limit_right": "the right limit switch",
         "estop": "the emergency stop"}
# What the operator does to press each switch, then to release it.
PRESS = {"limit_left": ("push the cart onto it", "move the cart back to the centre"),
         "limit_right": ("push the cart onto it", "move the cart back to the centre"),
         "estop": ("press its button", "release its button")}
POLE_TOLERANCE = 0.01         # counts per turn within 1 %: the pole comes back to rest
CART_TOLERANCE = 0.03         # a hand-measured distance within 3 %
MAX_VOLTS_SHARE = 0.25        # the pulse: at most a quarter of the output's full scale
MIN_TRAVEL_M = 1e-3           # the pulse must move the cart at least this far
MAX_TRAVEL_M = 0.10           # ... and never further


class CheckFailed(RunError):
    """A step saw something unexpected: the check stopped, output zero, nothing written."""


@dataclass(frozen=True)
class CheckConfig:
    """One ``cartpole rig-check``.

    Attributes
    ----------
    rig : str
        ``sim``, ``SCHEME:RIGFILE`` (sim, nidaqmx, comedi), or ``udp://HOST:PORT`` (a DAQ
        node; the calibration is then the built-in IP02's, and nothing is written back).
    distance : float
        How far [m] the operator moves the cart by hand, measured (0.02 to 0.3).
    volts : float
        The pulse's output [V, before the amplifier's gain], at most a quarter of the
        output's full scale.
    pulse_s : float
        The pulse's length [s] (0.05 to 1).
    rate : float
        Sampling during the pulse [Hz]: an NI card's sample clock runs at it.
    write : bool or None
        Write the calibration back: True without asking, False never, None ask.
    key_file : str
        ``udp://`` rigs: the key shared with the node (:func:`cartpole.hil.protocol.load_key`),
        as ``cartpole hil --key-file``.
    """

    rig: str = "sim"
    distance: float = 0.10
    volts: float = 1.0
    pulse_s: float = 0.3
    rate: float = 500.0
    write: bool | None = None
    key_file: str = str(DEFAULT_KEY_FILE)

    def __post_init__(self):
        for name, low, high in (("distance", 0.02, 0.3), ("pulse_s", 0.05, 1.0),
                                ("rate", 50.0, 5000.0), ("volts", 0.0, math.inf)):
            v = getattr(self, name)
            number = (not isinstance(v, bool) and isinstance(v, (int, float))
                      and math.isfinite(v))
            if not number or not (low < v if name == "volts" else low <= v <= high):
                raise InvalidValueError(
                    f"{name}={v!r} is not allowed: "
                    + ("a finite number > 0" if name == "volts" else f"from {low:g} to {high:g}"))
        if self.write not in (True, False, None):
            raise InvalidValueError(f"write={self.write!r} is not allowed: True, False or None")
        if self.rig.startswith("udp:"):
            load_key(self.key_file, missing=MISSING_KEY)    # refused before anything opens
        if self.write is not False and self.rig_file:
            # It may be written back at the end: by the output policy, before the rig moves.
            from cartpole.results.outputs import check_file
            try:
                check_file(self.rig_file, "rig file")
            except InvalidValueError as exc:
                raise InvalidValueError(f"{exc}; it is written back at the end (or give "
                                        "--no-write, write=False)") from None

    @property
    def rig_file(self) -> str | None:
        """The rig file's path in :attr:`rig`, if any."""
        return rig_file_path(self.rig)


class StdinOperator:
    """The operator at a terminal: ``say`` prints, ``ask`` reads a line (end of input stops
    the check)."""

    def __init__(self, out=None, read=input):
        import sys
        self.out = out or sys.stdout
        self.read = read

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def ask(self, step: str, text: str) -> str:
        try:
            return self.read(f"{text} ")
        except EOFError:
            raise CheckFailed(f"no answer at step {step!r} (end of input)") from None


class SimHand:
    """The operator's hands on the sim rig, which has no bench to touch: each prompt is shown
    and done by the check itself (the pole turned, the cart moved or put at a switch, the
    e-stop pressed) through :meth:`SimRig.hand`; questions (the write-back) go to
    ``operator``. What ``cartpole rig-check --rig sim`` runs, as a demonstration."""

    def __init__(self, rig, operator, distance: float):
        self.rig, self.operator, self.distance = rig, operator, distance

    def say(self, text: str) -> None:
        self.operator.say(text)

    def _at(self, x: float) -> None:
        self.rig.hand([-math.pi, 0.0, x, 0.0])

    def ask(self, step: str, text: str) -> str:
        if step == "write":
            return self.operator.ask(step, text)
        self.operator.say(f"{text} [sim rig: done by the check]")
        edge = self.rig.params.limit_switch + 0.005
        x = self.rig.physics.x
        if step == "pole_turn":
            self.rig.hand([x[0] + 2.0 * math.pi, 0.0, x[2], 0.0])
        elif step == "cart_move":
            self.rig.hand([x[0], 0.0, x[2] + self.distance, 0.0])
        elif step in ("cart_start", "pulse", "release_limit_left", "release_limit_right"):
            self._at(0.0)
        elif step in ("press_limit_left", "press_limit_right"):
            self._at(-edge if step.endswith("left") else edge)
        elif step in ("press_estop", "release_estop"):
            self.rig.hand(estop=step == "press_estop")
        return ""


def fit_pulse(t, x, m_eff: float):
    """``(F0, c)``: the force at rest and the damping of ``m_eff dv/dt = F0 - c v`` from rest
    fitted to positions ``x`` at times ``t`` (least squares; the time constant on a grid).

    When the force started is fitted too, between the first two samples: the output is
    written after the first, a card's acts at once, the sim rig's at the next sample, and a
    stall between the two starts it late (fitted from ``t = 0`` on a busy machine, the sim
    rig's 1.07 N/V read as 1.01).
    """
    t, x = np.asarray(t, float), np.asarray(x, float)
    onsets = np.concatenate(([0.0], np.linspace(t[0], t[min(1, len(t) - 1)], 11)))
    taus = np.geomspace(0.01, 5.0, 400)
    best = None
    for t_on in np.unique(onsets):
        s = np.clip(t - t_on, 0.0, None)[None, :]
        # x = F0/c (s - tau (1 - e^(-s/tau))) = F0 * g(s), c = m_eff / tau
        g = taus[:, None] / m_eff * (s - taus[:, None] * (1.0 - np.exp(-s / taus[:, None])))
        gg = np.einsum("ij,ij->i", g, g)
        ok = gg > 0
        if not ok.any():
            continue
        f0 = np.where(ok, g @ x / np.where(ok, gg, 1.0), 0.0)
        err = np.sum((x[None, :] - f0[:, None] * g) ** 2, axis=1)
        i = int(np.argmin(np.where(ok, err, np.inf)))
        if best is None or err[i] < best[0]:
            best = (float(err[i]), float(f0[i]), float(m_eff / taus[i]))
    return best[1], best[2]


def _on(sample) -> dict:
    return {"limit_left": sample.limit_left, "limit_right": sample.limit_right,
            "estop": sample.estop}


def rig_check(cfg: CheckConfig, operator, rig=None, clock=None, live=None) -> dict:
    """Run the check; returns what it measured and wrote (raises :class:`CheckFailed` when a
    step saw something unexpected).

    Parameters
    ----------
    cfg : CheckConfig
    operator : object with ``say(text)`` and ``ask(step, text) -> str``
        :class:`StdinOperator`, or a test's scripted hand.
    rig : Rig, optional
        An unopened rig to use instead of opening ``cfg.rig`` (tests).
    clock : RealClock or VirtualClock, optional
        Default: the rig's, else a RealClock.
    live : cartpole.hil.live.LiveView, optional
        A started live view: it draws every reading, and its DISARM stops the check.
    """
    from cartpole.signals import deferred_signals

    path = cfg.rig_file
    file = load_rig_file(path) if path else None
    clock = clock or getattr(rig, "clock", None) or RealClock()
    rig = rig if rig is not None else open_rig(cfg.rig, **_options(cfg, clock))
    if isinstance(rig, SimRig) and isinstance(operator, StdinOperator):
        operator = SimHand(rig, operator, cfg.distance)
    # A card's sample clock (nidaqmx: a SampleClock) paces the reads and the pulse.
    clock = getattr(rig, "clock", None) or clock
    if live is not None:
        from cartpole.hil.live.bringup import WatchedRig

        params = rig.params
        rig = WatchedRig(rig, live.feed, clock, CheckFailed, lambda code: dac_volts(
            code, params) * params.motor.amp_gain * params.motor.force_per_volt)
    p = rig.params
    top = MAX_VOLTS_SHARE * p.dac_range
    if cfg.volts > top:
        raise InvalidValueError(f"volts={cfg.volts!r} is not allowed: at most {top:g} V, a "
                                f"quarter of the output's +-{p.dac_range:g} V")
    report = {"rig": cfg.rig, "file": path, "updates": {}, "written": False}
    # Ctrl-C and SIGTERM: the output is zeroed in the handler, then the with block unwinds.
    # A rig that does not open (a udp node that never answers): a start-up failure.
    with started(cfg.rig, rig), deferred_signals(defer=False, on_signal=rig.zero_output):
        rig.zero_output()
        rig.disarm()
        operator.say(f"rig-check on {cfg.rig}: the amplifier is off and the output at zero "
                     "until the pulse step.")
        _nothing_pressed(_read(rig), "at the start, with nothing pressed")
        _check_pole(rig, operator, file, report)
        _check_cart(cfg, rig, operator, file, report)
        _check_switches(rig, operator)
        _check_pulse(cfg, rig, clock, operator, file, report)
    _write_back(cfg, path, report["updates"], operator, report)
    return report


def _options(cfg: CheckConfig, clock) -> dict:
    """What ``open_rig`` takes for ``cfg.rig``: an NI card's sample clock runs at
    ``cfg.rate``, a udp node's key is ``cfg.key_file``'s."""
    options = {"clock": clock}
    if cfg.rig.startswith("nidaqmx:"):
        options["period"] = 1.0 / cfg.rate
    if cfg.rig.startswith("udp:"):
        options["key"] = load_key(cfg.key_file, missing=MISSING_KEY)
    return options


def _tick(rig) -> None:
    """Wait for the card's next sample clock where one latches the counters (nidaqmx), so
    what is read next is the bench as it is now, not as the last tick saw it."""
    clock = getattr(rig, "clock", None)
    if getattr(clock, "paced", False):
        clock.next_tick()


def _read(rig):
    _tick(rig)
    return rig.read()


def _home(rig) -> None:
    _tick(rig)
    rig.home()


def _check_pole(rig, operator, file, report) -> None:
    """Step 2: the pole encoder's counts per turn and direction."""
    p, updates, say = rig.params, report["updates"], operator.say
    operator.ask("pole_rest", "Let the pole hang at rest, then press Enter.")
    _home(rig)
    operator.ask("pole_turn", "Turn the pole one full turn counter-clockwise (seen from "
                 "the front) and let it hang at rest again; press Enter.")
    n = _read(rig).pole_counts
    want = p.pole_counts_per_rev
    report["pole_counts_per_turn"] = n
    if abs(n) < want / 4:
        raise CheckFailed(f"the pole counter moved {n} counts for one turn (the rig "
                          f"file expects {want}): is the pole encoder connected and "
                          "powered, on the channel the file names?")
    say(f"pole: {n:+d} counts for one turn (the rig file: +{want}).")
    if n < 0:
        d = file.pole_encoder.direction if file else 1
        updates["pole_encoder.direction"] = -d
        say(f"  the pole encoder counts the other way: direction = {-d} fixes it.")
    if abs(abs(n) - want) > POLE_TOLERANCE * want:
        updates["pole_encoder.counts_per_rev"] = abs(n)
        say(f"  wrong counts_per_rev: measured {abs(n)}, the file says {want}.")


def _check_cart(cfg, rig, operator, file, report) -> None:
    """Step 3: the cart encoder's metres per count and direction."""
    p, updates, say = rig.params, report["updates"], operator.say
    operator.ask("cart_start", "Put the cart near the centre of the track and press "
                 "Enter.")
    _home(rig)
    operator.ask("cart_move", f"Move the cart {cfg.distance * 1000:.0f} mm to the right "
                 "by hand, measured, and press Enter.")
    c = _read(rig).cart_counts
    want_c = cfg.distance / p.cart_m_per_count
    report["cart_counts"] = c
    if abs(c) < want_c / 4:
        raise CheckFailed(f"the cart counter moved {c} counts for {cfg.distance:g} m "
                          f"(expected about {want_c:.0f}): is the cart encoder connected?")
    say(f"cart: {c:+d} counts for {cfg.distance * 1000:.0f} mm (the rig file: "
        f"+{want_c:.0f}).")
    if c < 0:
        d = file.cart_encoder.direction if file else 1
        updates["cart_encoder.direction"] = -d
        say(f"  the cart encoder counts the other way: direction = {-d} fixes it.")
    if abs(abs(c) - want_c) > CART_TOLERANCE * want_c:
        updates["cart_encoder.m_per_count"] = cfg.distance / abs(c)
        say(f"  m_per_count: measured {cfg.distance / abs(c):.4g}, the file says "
            f"{p.cart_m_per_count:.4g}.")


def _roles(rig) -> list:
    """The switches the rig has: a card's, those its rig file wires; the sim rig has all."""
    wiring = getattr(rig, "rig_file", None)
    return [r for r in ROLES if wiring is None or getattr(wiring, r) is not None]


def _check_switches(rig, operator) -> None:
    """Step 4: each limit switch and the e-stop, pressed (on, and only it) and released."""
    roles = _roles(rig)
    for role in roles:
        press, release = PRESS[role]
        name = ROLES[role].removeprefix("the ")
        operator.ask(f"press_{role}", f"{name}: {press} and hold it; press Enter.")
        on = _on(_read(rig))
        if not on[role]:
            raise CheckFailed(f"{ROLES[role]} does not read on while pressed: check its "
                              "line and its active level in the rig file")
        others = [r for r in roles if r != role and on[r]]
        if others:
            raise CheckFailed(f"pressing {ROLES[role]} also turned on "
                              f"{', '.join(ROLES[r] for r in others)}: lines swapped?")
        operator.ask(f"release_{role}", f"{name}: {release}; press Enter.")
        _nothing_pressed(_read(rig), f"after releasing {ROLES[role]}")
        operator.say(f"{ROLES[role]}: seen on, then off.")


def _check_pulse(cfg, rig, clock, operator, file, report) -> None:
    """Step 5: the pulse, and the force per volt fitted to it."""
    p = rig.params
    report.update(_pulse(cfg, rig, clock, operator, file))
    k = report["force_per_volt"]
    operator.say(f"pulse: the cart moved {report['pulse_travel_m'] * 1000:.1f} mm right; "
                 f"force per volt {k:.3g} N/V (the rig file: {p.motor.force_per_volt:.3g}), "
                 f"damping {report['damping']:.3g} N s/m (back-EMF and viscous, reported "
                 "only).")
    if file is not None and abs(k - p.motor.force_per_volt) > 0.05 * p.motor.force_per_volt:
        if hasattr(file.params.motor, "Kt"):     # motor constants: the measured pair
            report["updates"]["motor"] = {"force_per_volt": round(k, 4),
                                          "back_emf_damping": p.motor.back_emf_damping}
        else:
            report["updates"]["motor.force_per_volt"] = round(k, 4)


def _nothing_pressed(sample, when: str) -> None:
    on = [r for r, v in _on(sample).items() if v]
    if on:
        raise CheckFailed(f"{' and '.join(ROLES[r] for r in on)} reads on {when}: a stuck "
                          "switch, a broken wire or a wrong active level; the check stops")


def _pulse(cfg, rig, clock, operator, file) -> dict:
    """The pulse; the output zeroed and the amplifier off on every way out of it."""
    p = rig.params
    operator.ask("pulse", f"Centre the cart, let the pole hang at rest and keep clear of the "
                 f"track: the output goes to {cfg.volts:g} V for {cfg.pulse_s:g} s (the cart "
                 "should move right a few mm). Press Enter to start.")
    _home(rig)
    _nothing_pressed(_read(rig), "before the pulse")
    code = dac_code(cfg.volts, p)
    volts = dac_volts(code, p)
    period = 1.0 / cfg.rate
    ts, xs = [], []
    try:
        rig.arm()
        t0 = clock.now()
        k = 0
        while True:
            clock.sleep_until(t0 + k * period)
            s = rig.read()
            if s is None:
                raise CheckFailed("no sample from the rig during the pulse")
            t = s.t - t0
            if t > cfg.pulse_s:
                break
            if clock.now() - t0 > 2.0 * cfg.pulse_s:
                # Samples whose time stands still (a stale latch) would never end the pulse.
                raise CheckFailed(f"the pulse did not end: the rig's samples stopped at "
                                  f"t={t:.3f} s while its clock ran "
                                  f"{clock.now() - t0:.3f} s")
            if s.estop or s.limit_left or s.limit_right or not s.armed:
                raise CheckFailed(f"the pulse stopped at t={t:.3f} s: "
                                  + ("e-stop" if s.estop else "the amplifier went off"
                                     if not s.armed else "a limit switch"))
            if s.x < -MIN_TRAVEL_M:
                raise CheckFailed(
                    f"the cart moved left (x = {s.x * 1000:.1f} mm at t={t:.3f} s) under "
                    f"+{volts:g} V: the motor or its amplifier is wired reversed (the "
                    "encoder's direction was checked above); swap the motor leads"
                    + (" or set [actuator] direction active the other way"
                       if file is not None and file.actuator.kind == "pwm" else "")
                    + "; output zeroed, nothing written")
            if abs(s.x) > MAX_TRAVEL_M:
                raise CheckFailed(f"the cart ran {s.x * 1000:.0f} mm in the pulse: stopped")
            ts.append(t)
            xs.append(s.x)
            rig.write_code(code)
            k += 1
    finally:
        rig.zero_output()
        rig.disarm()
    travel = xs[-1] if xs else 0.0
    if travel < MIN_TRAVEL_M:
        raise CheckFailed(f"the cart moved {travel * 1000:.2f} mm under {volts:g} V: too "
                          "little to measure (friction holds it, or the amplifier is off); "
                          "give more --volts")
    cp = p.cart_pole
    m_eff = 1.0 / drift_and_gain(math.pi, 0.0, cp)[3]       # 1/b2, the pole hanging at rest
    f0, damping = fit_pulse(ts, xs, m_eff)
    gain = p.motor.amp_gain
    return {"pulse_volts": volts, "pulse_travel_m": travel, "m_eff": m_eff,
            "force_per_volt": (f0 + p.F_coulomb) / (gain * volts), "damping": damping}


def _write_back(cfg, path, updates, operator, report) -> None:
    if not updates:
        operator.say("The rig file matches the bench." if path else
                     "The rig matches its calibration.")
        return
    if path is None:
        operator.say("No rig file to write to (give --rig SCHEME:RIGFILE).")
        return
    lines = "\n".join(f"  {k} = {v!r}" for k, v in updates.items())
    operator.say(f"To write into {path}:\n{lines}")
    yes = cfg.write
    if yes is None:
        yes = operator.ask("write", f"Write these into {path}? [y/N]").strip().lower() in (
            "y", "yes")
    if yes:
        update_rig_file(path, updates)
        report["written"] = True
        operator.say(f"Written: {path}.")
    else:
        operator.say("Not written.")
