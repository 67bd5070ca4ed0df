"""How well each velocity estimator serves the laws on the sim rig: noise on ``S1`` and lag.

One trajectory per loop rate on the rig physics (:mod:`plant.rig`: quantized
encoder counts, sampling jitter, a 12-bit DAC, the force of one sample applied at
the next): a law fed the *true* state balances the rig's pole. Every estimator runs on the same counts at the same instants; none
acts on the loop, so the figures compare estimators, not closed loops. Two
drivers, two regimes a law puts an estimator in: ``lqr``, the LQR baseline on
the true state plus a force of three sines (1.3, 3.7 and 7.9 Hz, 1.5 N each)
that keeps the pole and the cart moving; ``astdtsmc``, the rig preset of
ASTDTSMC on the true state, whose sampled super-twisting force flips at almost
every sample (its chattering): a pole acceleration no smooth model
expects.

For each estimator and rate: the lag [ms] is the delay ``d`` that best explains the
estimate as the true signal late by ``d`` (least squares over 0 to 30 ms, in steps
of 0.05 ms); the noise is the RMS of what is left at that delay. ``S1`` is the
pole surface of ASTDTSMC with the swing-up preset's gains, the chattering ones the
estimators were chosen against (``cartpole.hil.presets.SWINGUP_GAINS``),
computed from the angle, position and velocities each estimator gives the law;
``S1 err`` is the RMS of its difference from the true ``S1`` (what the law sees).

``cartpole estimation [--stop-time S]`` prints the table;
:func:`study` returns its rows and :func:`table` formats them. ``--hil`` prints
instead what each estimator does in the closed loop: :func:`hil_rows` runs the HIL
master (virtual clock, the controller FMU) for LQR and ASTDTSMC with each estimator,
catch 30 s and swing-up 60 s, at 1 kHz and 200 Hz, each log scored as the rig study
scores it (the force above 2 Hz over the balanced stretch, ...).
"""
from __future__ import annotations

import math
import random

import numpy as np

import controller
from controller.estimators import (JERK_CART, JERK_POLE, MASTER_ESTIMATORS, NOISE_COUNTS,
                                   FilteredDifference, KinematicKalman)
from controller.surfaces import sliding_surfaces
from plant.rig import Encoders, RigParams, RigPhysics, dac_code, dac_volts, jitter

from cartpole.hil.loop import Compensation
from cartpole.hil.presets import RIG_MODEL, SWINGUP_GAINS

__all__ = ["RATES", "DRIVERS", "CANDIDATES", "hil_rows", "hil_table", "trajectory",
           "lag_and_noise", "study", "table", "page"]


RATES = (1000.0, 200.0)
SKIP_S = 1.0                    # the first second: the estimators start from rest
MAX_LAG_S = 0.03
# The lqr driver's excitation: 1.5 N at each of these frequencies [Hz].
EXCITATION_N, EXCITATION_HZ = 1.5, (1.3, 3.7, 7.9)
DRIVERS = ("lqr", "astdtsmc")


def _kalman(jerk_pole, jerk_cart, noise_counts=NOISE_COUNTS):
    return lambda Ts, rig: (KinematicKalman(Ts, jerk_pole, rig.pole_rad_per_count, noise_counts),
                            KinematicKalman(Ts, jerk_cart, rig.cart_m_per_count, noise_counts))


def _difference(hz):
    return lambda Ts, rig: (FilteredDifference(hz), FilteredDifference(hz))


# Label, the name it runs under (controller.estimators.ESTIMATORS, or None: not selectable)
# and the factory of its (pole, cart) pair. The default ones first. The Kalman filters are
# designed for NOISE_COUNTS of encoder noise but the one for quantization alone.
CANDIDATES = (
    ("difference 40 Hz", "difference", _difference(40.0)),
    ("difference 20 Hz", None, _difference(20.0)),
    (f"kalman, jerk {JERK_POLE / 4:g} / {JERK_CART / 4:g}", None,
     _kalman(JERK_POLE / 4, JERK_CART / 4)),
    (f"kalman, jerk {JERK_POLE:g} / {JERK_CART:g}, quantization only", None,
     _kalman(JERK_POLE, JERK_CART, 0)),
    (f"kalman, jerk {JERK_POLE:g} / {JERK_CART:g} (as `kalman`)", "kalman",
     _kalman(JERK_POLE, JERK_CART)),
    (f"kalman, jerk {JERK_POLE * 4:g} / {JERK_CART * 4:g}", None,
     _kalman(JERK_POLE * 4, JERK_CART * 4)),
)


def trajectory(rate: float, stop_time: float = 10.0, seed: int = 0, rig: RigParams = RigParams(),
               driver: str = "lqr"):
    """The sampled run: a dict of arrays ``t``, ``theta``, ``omega``, ``x``, ``v`` (true),
    ``theta_q``, ``x_q`` (from the counts), at every sample of ``rate`` [Hz], under
    ``driver`` (:data:`DRIVERS`)."""
    Ts = 1.0 / rate
    if driver == "lqr":
        law = controller.make_controller(controller.preset("lqr", Ts=Ts, **RIG_MODEL))
    else:
        law = controller.make_controller(controller.preset(driver, Ts=Ts, **SWINGUP_GAINS))
    excite = EXCITATION_N if driver == "lqr" else 0.0
    ph = RigPhysics(rig, x0=(math.radians(3.0), 0.0, 0.0, 0.0))
    enc = Encoders(rig)
    enc.home((-math.pi, 0.0, 0.0, 0.0))            # counters zero with the pole hanging
    ph.armed = True
    rng = random.Random(seed)
    compensation = Compensation(rig)                 # the master's back-EMF and viscous part
    pending = 0.0
    n = int(round(stop_time * rate))
    out = {k: np.empty(n) for k in ("t", "theta", "omega", "x", "v", "theta_q", "x_q")}
    for k in range(n):
        t = max(ph.t, k * Ts + jitter(rng, rig))
        ph.advance(t - ph.t)
        ph.volts = pending                           # the last sample's command acts now
        x1, x2, x3, x4 = ph.x
        theta_q, x_q = enc.si(*enc.counts(ph.x))
        for key, val in zip(out, (t, x1, x2, x3, x4, theta_q, x_q)):
            out[key][k] = val
        u = law.step(x1, x2, x3, x4) + compensation.force(x4, balancing=False) + excite * sum(
            math.sin(2.0 * math.pi * f * t) for f in EXCITATION_HZ)
        pending = dac_volts(dac_code(u / rig.motor.force_per_volt, rig), rig)
    return out


def lag_and_noise(t, estimate, truth_t, truth):
    """``(lag [s], noise RMS)``: the delay that best fits ``estimate`` to ``truth`` late by it,
    and the RMS of the residual there."""
    best = (math.inf, 0.0)
    for d in np.arange(0.0, MAX_LAG_S + 1e-12, 5e-5):
        r = estimate - np.interp(t - d, truth_t, truth)
        rms = float(np.sqrt(np.mean(r * r)))
        if rms < best[0]:
            best = (rms, float(d))
    return best[1], best[0]


def _run(estimator, q, t):
    """The estimator's rates and positions over the samples ``q`` at ``t``."""
    rates, positions = np.empty(len(q)), np.empty(len(q))
    for k, (qk, tk) in enumerate(zip(q, t)):
        rates[k] = estimator.update(qk, tk)
        positions[k] = estimator.position
    return rates, positions


def study(rates=RATES, stop_time: float = 10.0, seed: int = 0, candidates=CANDIDATES,
          drivers=DRIVERS) -> list:
    """Every candidate at every rate and driver: a list of dicts ``driver``, ``rate_hz``,
    ``estimator``, ``name``,
    ``omega_lag_ms``, ``omega_noise``, ``v_lag_ms``, ``v_noise``, ``s1_err``, ``s1_noise``,
    ``s1_lag_ms``."""
    rig = RigParams()
    rows = []
    for driver, rate in ((d, r) for d in drivers for r in rates):
        Ts = 1.0 / rate
        run = trajectory(rate, stop_time, seed, rig, driver)
        gains = controller.preset("astdtsmc", Ts=Ts, **SWINGUP_GAINS)
        s1_true = np.array([sliding_surfaces(*x, gains)[0] for x in zip(
            run["theta"], run["omega"], run["x"], run["v"])])
        keep = run["t"] >= SKIP_S
        t = run["t"]
        for label, name, make in candidates:
            pole, cart = make(Ts, rig)
            w, th = _run(pole, run["theta_q"], t)
            v, xx = _run(cart, run["x_q"], t)
            # What the law sees: the estimator's angle and position too (the Kalman filter's
            # are filtered, the difference's the samples).
            s1 = np.array([sliding_surfaces(*x, gains)[0] for x in zip(th, w, xx, v)])
            w_lag, w_noise = lag_and_noise(t[keep], w[keep], t, run["omega"])
            v_lag, v_noise = lag_and_noise(t[keep], v[keep], t, run["v"])
            s_lag, s_noise = lag_and_noise(t[keep], s1[keep], t, s1_true)
            err = s1[keep] - s1_true[keep]
            rows.append({"driver": driver, "rate_hz": rate, "estimator": label, "name": name,
                         "omega_lag_ms": w_lag * 1e3, "omega_noise": w_noise,
                         "v_lag_ms": v_lag * 1e3, "v_noise": v_noise,
                         "s1_err": float(np.sqrt(np.mean(err * err))),
                         "s1_lag_ms": s_lag * 1e3, "s1_noise": s_noise})
    return rows


def table(rows) -> str:
    """The rows of :func:`study` as a Markdown table."""
    lines = ["| driver | rate | estimator | omega lag [ms] | omega noise [rad/s] | v lag [ms] | "
             "v noise [m/s] | S1 err [rad/s] | S1 lag [ms] | S1 noise [rad/s] |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['driver']} | {r['rate_hz']:g} Hz | {r['estimator']} | {r['omega_lag_ms']:.2f} | "
                     f"{r['omega_noise']:.3g} | {r['v_lag_ms']:.2f} | {r['v_noise']:.3g} | "
                     f"{r['s1_err']:.3g} | {r['s1_lag_ms']:.2f} | {r['s1_noise']:.3g} |")
    return "\n".join(lines)


HIL_RUNS = (("catch", 30.0), ("swingup", 60.0))


def hil_rows(controller_fmu, methods=("lqr", "astdtsmc"), estimators=MASTER_ESTIMATORS,
             runs=HIL_RUNS, rates=RATES, folder=None) -> list:
    """One HIL run (sim rig, virtual clock) per method, estimator, preset and rate: the
    summary's ``balanced`` and the rig study's scoring of its log
    (:func:`cartpole.results.balance.balance_quality`: the force above 2 Hz, its dominant
    frequency and peak-to-peak, theta's std over the balanced stretch, ...)."""
    import tempfile
    from pathlib import Path

    from cartpole.hil.master import HilConfig, read_log, run_hil
    from cartpole.results.balance import balance_quality
    from plant import interface

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for method, est, (preset, duration), rate in ((m, e, r, f) for r in runs for f in rates
                                                      for m in methods for e in estimators):
            log = Path(folder or tmp) / f"{method}_{est}_{preset}_{rate:g}.csv"
            s = run_hil(HilConfig(controller=str(controller_fmu), preset=preset, rate=rate,
                                  method=interface.code("controller", "method", method),
                                  duration=duration, clock="virtual", plots=False,
                                  estimator=est, log=str(log)))
            cols = read_log(log, ("t_sample", "mode", "theta", "x", "u_applied"))
            rows.append({"method": method, "estimator": est, "preset": preset,
                         "rate_hz": rate, "balanced": s["balanced"],
                         **balance_quality(cols, RigParams().max_force)})
    return rows


def hil_table(rows) -> str:
    """The rows of :func:`hil_rows` as a Markdown table."""
    lines = ["| run | rate | method | estimator | balanced | force RMS above 2 Hz [N] | "
             "dominant [Hz] | force peak-to-peak [N] | theta std [deg] | max \\|theta\\|, "
             "last 10 s [deg] | max \\|x\\| [m] |",
             "|---|---:|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['preset']} | {r['rate_hz']:g} Hz | {r['method']} | "
                     f"{r['estimator']} | {'yes' if r['balanced'] else 'no'} | "
                     f"{r['u_rms_above_2hz_n']:.3f} | {r['u_dominant_hz']:.1f} | "
                     f"{r['u_peak_to_peak_n']:.2f} | {r['theta_std_deg']:.3f} | "
                     f"{r['max_abs_theta_last10_deg']:.2f} | {r['max_abs_x_m']:.3f} |")
    return "\n".join(lines)



def page(table_text: str, command: str, written_to: str, hil: bool) -> str:
    """A results page of :func:`table` (or, ``hil``, :func:`hil_table`): the command and the
    machine, what was measured, the table."""
    from cartpole.results.outputs import page_header

    if hil:
        title = "# Velocity estimators in the closed loop"
        what = ("HIL runs on the sim rig (calibrated IP02, virtual clock, the controller "
                "FMU): LQR and ASTDTSMC with their rig gains (the swing-up rows: their "
                "swing-up gains) and each estimator of "
                "`cartpole hil --estimator`, the catch (30 s) and the swing-up (60 s), at "
                "1 kHz and 200 Hz. Each log is scored as the rig study scores it, over the "
                "balanced stretch from 2 s after the catch or the handover: the force's RMS "
                "above 2 Hz, its dominant frequency and peak-to-peak, theta's std; "
                "|theta| over the last 10 s, |x| over the run.")
    else:
        title = "# Velocity estimators on the rig's encoders"
        what = ("One sampled trajectory per loop rate and driver on the sim rig's physics "
                "(quantized encoders, sampling jitter, the 12-bit DAC); every estimator runs "
                "on the same counts and none acts on the loop. Lag: the delay that best "
                "explains the estimate as the true signal late by it; noise: the RMS left at "
                "that delay; S1: ASTDTSMC's pole surface from each estimator's state, its "
                "RMS error against the true S1. The force-model filter (`model`, the "
                "presets' default) needs the force the law applies, which this open-loop "
                "harness does not feed it: its figures are in the closed-loop page "
                "(`cartpole estimation --hil`).")
    return (page_header(command, written_to) + "\n" + title + "\n\n" + what + "\n\n"
            + table_text + "\n")
