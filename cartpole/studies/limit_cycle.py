"""The limit cycle's cause
=======================

    cartpole limit-cycle --out DIR [--methods ...] [--workers N] [--stop-time S] [--resume]

On the calibrated sim rig (1 kHz, virtual clock, the ``catch`` preset) the paper's equivalent
control held the pole with a force oscillating at 8-10 Hz (docs/chattering.md). This study
switches one factor at a time from the baseline, each method's catch preset as it is
(:data:`FACTORS`: the encoders 10x and 100x finer, the filtered difference instead of the
Kalman filter or the filter designed for 0 or 5 counts of noise instead of 2, a 500 or
250 Hz loop, one or two samples of extra actuator delay, the cart's Coulomb friction off
(and none compensated) or doubled, the master's Coulomb compensation off, ASTDTSMC's
implicit super-twisting, and the paper's law on the rig gains,
``zdot_cutoff = phi_st = 0``), and tabulates per method and level the cycle's frequency
(``u_dominant_hz``) and amplitude (``u_rms_above_2hz_n``, ``u_peak_to_peak_n``) and
``theta_std_deg`` (:func:`cartpole.results.balance.balance_quality`), beside what the
linearized sampled loop predicts (:func:`predict`). Each run is the rig study's
(:func:`cartpole.studies.rig_study.run_case`) on Dask. Outputs: ``DIR/results.csv`` (a row
per run; ``docs/data.md``), ``DIR/limit_cycle.md`` (the table per method),
``DIR/force_psd.png`` and its data ``DIR/force_psd.csv`` (each method's force PSD, of its
baseline and with the presets' model filter). The
default run's page is docs/results/limit_cycle.md.

The prediction: the discrete controller (the master's :class:`cartpole.hil.loop.Estimator`,
the law of :func:`controller.make_controller`, the compensation ``u + kb v``) linearized
numerically through ``get_state``/``set_state`` (:func:`controller_model`), the rig from
:class:`plant.rig.RigPhysics` with the one-sample delay and a zero-order hold
(:func:`plant_model`), the loop closed with python-control, each encoder's quantization as
white noise of variance ``q^2/12``. Where it cannot apply, the table says so:

- a linearized loop with a pole outside the unit circle is a self-sustained oscillation
  whose amplitude the nonlinearities set (boundary layers, the force limit), not the
  noise: its frequency is given, no RMS;
- DTSMC and ADTSMC's terminal surfaces (fractional powers with no finite slope at 0) are
  linearized as secants over one encoder count, which does not predict them;
- ASTDTSMC with the paper's ``phi_st = 0``: the super-twisting term ``|S1|^(1/2) sign(S1)``
  has infinite gain at ``S1 = 0``, a describing-function limit cycle rather than noise
  through a linear loop, and is not predicted; with a rig preset's ``phi_st > 0`` the term is
  linear within the layer and is linearized like the others;
- Coulomb friction is left out of the linear model (its ``tanh`` at 1 mm/s would linearize to
  a 400 N s/m damper), and so is the master's compensation of it: those rows carry the
  baseline's prediction;
- the white-noise model of the quantizer underestimates the amplitude where the pole moves
  only a count or two (for LQR on the old rig gains 0.19 N predicted against 0.58 N
  simulated; the same linearized loop fed the real quantizer gave about 0.8 N), while the
  frequency of a lightly damped mode is predicted within a few percent.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import types
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import controller

from cartpole.cosim import paths
from cartpole.errors import InvalidValueError
from cartpole.hil.presets import COULOMB_COMPENSATION
from cartpole.results.balance import FORCE_CUTOFF_HZ, METRICS, MIN_STRETCH_S, SETTLE_S
from cartpole.results.columns import Column, Table, write_metadata
from cartpole.results.csvio import read_rows
from cartpole.results.outputs import check_folder, folder_lock, open_file, page_header, replace, write_text
from cartpole.results.records import PSD_SEGMENT_S, psd
from cartpole.studies import rig_study

__all__ = ["KNOBS", "BASELINE", "FACTORS", "PRESET", "DEFAULT_STOP_S", "PSD_MAX_HZ",
           "RESULT_FIELDS", "PREDICTION_FIELDS", "LIMIT_CYCLE", "FORCE_PSD", "LimitCycleStudy", "factor_table",
           "design_gains", "rig_run", "run_case", "plant_model", "controller_model",
           "predict", "force_spectrum", "run_limit_cycle", "summarize", "markdown",
           "write_force_psd", "plot_force_psd", "read_results"]

PRESET = "catch"                 # every run: the method's catch preset (cartpole.hil.presets)
DEFAULT_STOP_S = 30.0            # [s]: each run's length
PSD_MAX_HZ = 50.0                # [Hz]: force_psd.csv and its figure end here

# A run's settings, each a column of results.csv, and their values on the baseline: the
# calibrated rig at 1 kHz with the preset as it is.
KNOBS = ("encoder_scale", "estimator", "kalman_noise_counts", "rate_hz",
         "extra_delay_samples", "coulomb_scale", "coulomb_compensation", "discretization",
         "design")
BASELINE = {"encoder_scale": 1, "estimator": "kalman",
            "kalman_noise_counts": rig_study.RUN_OPTIONS["kalman_noise_counts"],
            "rate_hz": 1000.0, "extra_delay_samples": 0, "coulomb_scale": 1.0,
            "coulomb_compensation": COULOMB_COMPENSATION, "discretization": 1,
            "design": "preset"}
# Each factor's levels, switched one at a time from the baseline: (level, its settings).
FACTORS = {
    "encoders": (("10x finer", {"encoder_scale": 10}), ("100x finer", {"encoder_scale": 100})),
    "estimator": (("difference 40 Hz", {"estimator": "difference"}),
                  ("kalman, 0 counts", {"kalman_noise_counts": 0}),
                  ("kalman, 5 counts", {"kalman_noise_counts": 5}),
                  ("model filter", {"estimator": "model"})),
    "loop rate": (("500 Hz", {"rate_hz": 500.0}), ("250 Hz", {"rate_hz": 250.0})),
    "actuator delay": (("+1 sample", {"extra_delay_samples": 1}),
                       ("+2 samples", {"extra_delay_samples": 2})),
    # with none compensated: no friction, none added
    "coulomb friction": (("0", {"coulomb_scale": 0.0, "coulomb_compensation": 0.0}),
                         ("2x", {"coulomb_scale": 2.0})),
    "coulomb compensation": (("none", {"coulomb_compensation": 0.0}),),
    "discretization": (("implicit", {"discretization": 2}),),
    "design": (("paper's law", {"design": "paper"}),),
}
BASELINE_ROW = ("baseline", "preset")       # (factor, level) of the baseline's row
MODEL_ROW = ("estimator", "model filter")   # the presets' own estimator: the cure's row
# The rows whose force spectra the study keeps: name suffix of the file and of its PSD column.
PSD_ROWS = {BASELINE_ROW: "", MODEL_ROW: "_model"}
# What the linearized loop predicts and how far it applies.
PREDICTION_FIELDS = ("predicted_hz", "predicted_rms_n", "mode_hz", "mode_abs_z", "prediction")
RESULT_FIELDS = ("run", "method", "factor", "level", *KNOBS, "balanced", "balance_start_s",
                 *METRICS, *PREDICTION_FIELDS, "stop_reason")
# A run's identity on --resume: these as text, the numeric settings as numbers.
IDENTITY = ("method", "factor", "level", "estimator", "design")


def _limit_cycle_columns() -> dict:
    """The limit-cycle study's columns: the rig study's where they mean the same."""
    own = {
        "factor": ("", "the factor switched from the baseline (baseline: none; "
                       "cartpole.studies.limit_cycle.FACTORS)"),
        "level": ("", "its level (preset on the baseline row)"),
        "encoder_scale": ("1", "the encoders' resolution over the calibrated one's: 10 is 10x "
                               "finer (the sim rig and the master both)"),
        "kalman_noise_counts": ("1", "the encoder noise the Kalman filter was designed for "
                                     "(the rig's own noise is 0)"),
        "extra_delay_samples": ("1", "actuator delay beyond the DAQ's one sample, in samples"),
        "coulomb_scale": ("1", "the cart's Coulomb friction over the calibrated 0.4 N (the "
                               "physics only; the master knows the calibrated rig)"),
        "coulomb_compensation": ("1", "the share of the calibrated Coulomb friction the master "
                                      "adds while the FMU balances (cartpole.hil.loop."
                                      "Compensation)"),
        "discretization": ("1", "the FMU's discretization code: 1 explicit, 2 implicit "
                                "super-twisting (ASTDTSMC)"),
        "design": ("", "preset: the catch preset's gains as they are; paper: the same with "
                       "zdot_cutoff = 0 and phi_st = 0, the paper's law"),
        "predicted_hz": ("Hz", "the linearized loop's force PSD peak above "
                               f"{FORCE_CUTOFF_HZ:g} Hz, the quantizers as white noise "
                               "(empty when unstable or not predicted)"),
        "predicted_rms_n": ("N", f"the linearized loop's force RMS above {FORCE_CUTOFF_HZ:g} "
                                 "Hz, the quantizers as white noise (empty when unstable or "
                                 "not predicted)"),
        "mode_hz": ("Hz", "frequency of the linearized closed loop's least damped oscillatory "
                          f"pole above {FORCE_CUTOFF_HZ:g} Hz"),
        "mode_abs_z": ("1", "its abs(z): above 1 the linear loop oscillates by itself"),
        "prediction": ("", "why the prediction does not apply, or what it leaves out (empty: "
                           "it applies as it stands)"),
    }
    return {n: own.get(n) or rig_study.RESULT_COLUMNS[n] for n in RESULT_FIELDS}


LIMIT_CYCLE = Table(
    "limit_cycle", "Limit-cycle study, one row per run",
    "`cartpole limit-cycle --out DIR`: `DIR/results.csv`, in the order the runs finish",
    tuple(Column(n, *c) for n, c in _limit_cycle_columns().items()),
    f"Each method's catch preset on the calibrated sim rig, one factor switched at a "
    f"time from the baseline. The balanced stretch starts {SETTLE_S:g} s after the "
    "catch, as in the rig study. The predicted columns are the linearized sampled "
    "loop's (cartpole.studies.limit_cycle.predict), not the run's.")
FORCE_PSD = Table(
    "force_psd", "Force PSD of each method's baseline and with the presets' model filter (the "
    "limit-cycle study's figure)",
    "`cartpole limit-cycle --out DIR`: `DIR/force_psd.csv`, the data "
    "`DIR/force_psd.png` draws",
    (Column("freq_hz", "Hz", "frequency of the bin"),
     *(Column(f"psd_{m}{suffix}", "N^2/Hz", f"one-sided Welch PSD ({PSD_SEGMENT_S:g} s "
              f"Hann segments) of {m}'s applied force over its balanced stretch, {what}; nan "
              "when the study did not run it or it never balanced")
       for m in controller.METHODS
       for suffix, what in (("", "baseline (the kinematic Kalman filter)"),
                            ("_model", "with the presets' model filter")))),
    f"Bins from 0 to {PSD_MAX_HZ:g} Hz.")
NUMBERS = tuple(k for k in KNOBS if k not in IDENTITY)
# The sliding-mode laws' settings that the design factor zeroes (LQR reads neither).
_PAPER_LAW = {"dsmc": ("zdot_cutoff",), "dtsmc": ("zdot_cutoff",), "adtsmc": ("zdot_cutoff",),
              "astdtsmc": ("zdot_cutoff", "phi_st"), "lqr": ()}


def _code(method: str) -> int:
    return controller.METHODS.index(method) + 1


def design_gains(method: str, design: str) -> dict:
    """The gains ``method`` runs in the catch preset: ``design='preset'`` its rig gains as
    they are (:func:`cartpole.hil.presets.gains_for`); ``'paper'`` the same with the paper's
    law (``zdot_cutoff = 0``, ``phi_st = 0``)."""
    from cartpole.hil.presets import PRESETS, gains_for

    gains = gains_for(PRESETS[PRESET], _code(method))
    if design == "paper":
        gains.update(zdot_cutoff=0.0, phi_st=0.0)
    return gains


def _skip(method: str, knobs: dict) -> str:
    """Why ``method`` does not run this level ("" when it does)."""
    if knobs["discretization"] == 2 and method != "astdtsmc":
        return "the implicit discretization is of ASTDTSMC's super-twisting term only"
    if knobs["design"] == "paper":
        names = _PAPER_LAW[method]
        if not names:
            return "LQR has neither zdot nor a super-twisting term"
        gains = design_gains(method, "preset")
        if all(gains.get(n, 0.0) == 0.0 for n in names):
            return (f"the preset runs the paper's law already ({' = '.join(names)} = 0): "
                    "the baseline is this level")
    return ""


def factor_table(methods) -> list[dict]:
    """Every (method, factor, level) of the study, in order: per method its baseline, then
    each factor's levels (:data:`FACTORS`), each with its settings (:data:`KNOBS`) and
    ``skip``, why the method does not run it ("" when it does)."""
    out = []
    for method in methods:
        levels = [(*BASELINE_ROW, {})] + [(f, name, over) for f, levels in FACTORS.items()
                                          for name, over in levels]
        for factor, level, over in levels:
            knobs = {**BASELINE, **over}
            out.append({"method": method, "factor": factor, "level": level, **knobs,
                        "skip": _skip(method, knobs)})
    return out


@dataclass
class LimitCycleStudy:
    """The limit-cycle study; every field is checked on construction (ValueError naming it).

    Parameters
    ----------
    methods : list of str
        Of ``controller.METHODS``.
    stop_time : float
        Each run's length [s].
    """

    methods: list = field(default_factory=lambda: list(controller.METHODS))
    stop_time: float = DEFAULT_STOP_S

    def __post_init__(self):
        m = self.methods
        if not isinstance(m, (list, tuple)) or not m or any(
                v not in controller.METHODS for v in m) or len(set(m)) < len(m):
            raise InvalidValueError(f"methods={m!r} is not allowed: give each of "
                                    f"{', '.join(controller.METHODS)} at most once")
        self.methods = list(m)
        v = self.stop_time
        low = SETTLE_S + MIN_STRETCH_S
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(v) and low < v <= 3600):
            raise InvalidValueError(f"stop_time={v!r} is not allowed: seconds in ({low:g}, "
                                    "3600] (a catch needs a balanced stretch to judge)")

    def runs(self) -> list[dict]:
        """Every level a method runs (:func:`factor_table` without the skipped), numbered."""
        rows = [r for r in factor_table(self.methods) if not r["skip"]]
        return [{"run": k, **{n: v for n, v in r.items() if n != "skip"}}
                for k, r in enumerate(rows)]


def rig_run(run: dict) -> dict:
    """The run of :func:`cartpole.studies.rig_study.run_case` that ``run`` is: the catch
    preset on the calibrated rig (variant 0) with ``run``'s settings
    (:data:`~cartpole.studies.rig_study.RUN_OPTIONS`)."""
    design = run["design"]
    return {"run": run["run"], "preset": PRESET, "method": run["method"],
            # {} runs the method's rig gains; the paper's law: those gains, two set to 0
            "gains": "{}" if design == "preset" else json.dumps(
                design_gains(run["method"], design), sort_keys=True),
            "estimator": run["estimator"], "variant": 0,
            **{**rig_study.NOMINAL, "rate_hz": float(run["rate_hz"])},
            **{k: run[k] for k in rig_study.RUN_OPTIONS}}


def force_spectrum(cols: dict) -> tuple[np.ndarray, np.ndarray]:
    """The applied force's Welch PSD over a HIL log's balanced stretch (from
    :data:`~cartpole.results.balance.SETTLE_S` after the FMU took over), as
    :func:`~cartpole.results.records.dominant_frequency` reads it: ``(freqs [Hz],
    psd [N^2/Hz])``; empty when the run never balanced."""
    t = np.asarray(cols["t_sample"], float)
    u = np.asarray(cols["u_applied"], float)
    on = np.array([m == "balance" for m in cols["mode"]], bool)
    if not on.any():
        return np.empty(0), np.empty(0)
    start = float(t[on][0]) + SETTLE_S
    late = on & (t >= start)
    if late.sum() < 2:
        return np.empty(0), np.empty(0)
    period = float(np.median(np.diff(t[late])))
    return psd(t[late], u[late], start, period, PSD_SEGMENT_S)


def _write_spectrum(path: Path, freqs, density) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    with open_file(tmp, "w") as f:
        np.savetxt(f, np.column_stack([freqs, density]), delimiter=",",
                   header="freq_hz,psd_n2_per_hz", comments="")
    replace(tmp, path)


def run_case(run: dict, study_dict: dict, fmus) -> dict:
    """One run on a worker: :func:`cartpole.studies.rig_study.run_case` of :func:`rig_run`,
    with the run's factor, level and settings and :func:`predict`'s columns; never raises.

    A baseline run whose ``run`` has ``spectrum`` (a file path) writes its force spectrum
    there (:func:`force_spectrum`, two columns), so the workers share the out folder."""
    study = LimitCycleStudy(**study_dict)
    inner = asdict(rig_study.RigStudy(methods=[run["method"]], presets=[PRESET], variants=0,
                                      duration_catch=float(study.stop_time)))
    target = run.get("spectrum")
    on_log = None if not target else (
        lambda cols: _write_spectrum(Path(target), *force_spectrum(cols)))
    row = rig_study.run_case(rig_run(run), inner, fmus, on_log=on_log)
    row.update({k: run[k] for k in ("run", "method", "factor", "level", *KNOBS)})
    try:
        row.update(predict(run["method"], run))
    except Exception as exc:             # recorded, never raised
        row.update(dict.fromkeys(PREDICTION_FIELDS[:-1], math.nan),
                   prediction=f"failed: {type(exc).__name__}: {exc}"[:300])
    return row


# ---- the prediction: the linearized sampled loop, the quantizers as white noise ----------

def plant_model(physics, period: float, delay_samples: int = 1):
    """The rig linearized at upright, at rest, sampled: ``control.StateSpace`` from the force
    the master writes [N] (``u + kb v``) to the sampled angle and position [rad, m].

    The continuous model is :class:`plant.rig.RigPhysics` (motor back-EMF, viscous friction of
    cart and pivot; its Coulomb friction left out: a relay, no linear term) differentiated
    numerically at upright; discretized with a zero-order hold over ``period`` [s]; the force
    acts ``delay_samples`` samples after it was written (1: the DAQ's one-sample delay).
    """
    import control
    from plant.rig import RigPhysics

    ph = RigPhysics(dataclasses.replace(physics, F_coulomb=0.0))
    ph.armed = True
    per_volt = physics.motor.force_per_volt * physics.motor.amp_gain

    def f(x, force):
        ph.volts = force / per_volt
        a1, a2 = ph.accelerations(*x)
        return np.array([x[1], a1, x[3], a2])

    h = 1e-6                             # central differences: the model is smooth here
    zero = np.zeros(4)
    A = np.column_stack([(f(e, 0.0) - f(-e, 0.0)) / (2 * h) for e in np.eye(4) * h])
    B = ((f(zero, h) - f(zero, -h)) / (2 * h)).reshape(4, 1)
    C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    sampled = control.c2d(control.ss(A, B, C, np.zeros((2, 1))), period, "zoh")
    n = int(delay_samples)
    if n == 0:
        return sampled
    shift = np.eye(n, k=-1)
    into, out = np.zeros((n, 1)), np.zeros((1, n))
    into[0, 0], out[0, -1] = 1.0, 1.0
    return control.series(control.ss(shift, into, out, np.zeros((1, 1)), period), sampled)


class _MasterLaw:
    """The controller as the HIL master runs it, one sample at a time: its
    :class:`cartpole.hil.loop.Estimator`, then the law of :func:`controller.make_controller`
    (the FMU's), then the back-EMF and friction compensation ``u + kb v``."""

    def __init__(self, method: str, knobs: dict, params):
        import dataclasses as dc

        from cartpole.hil.loop import Compensation, Estimator
        from cartpole.hil.master import HilConfig, controller_params
        from cartpole.hil.presets import PRESETS
        from cartpole.hil.rigs.sim import SimRig

        code = _code(method)
        preset = dc.replace(PRESETS[PRESET], method=code,
                            gains=design_gains(method, knobs["design"]))
        cfg = HilConfig(preset=preset, method=code, rate=float(knobs["rate_hz"]),
                        estimator=knobs["estimator"], plots=False, clock="virtual",
                        kalman_noise_counts=int(knobs["kalman_noise_counts"]),
                        discretization=int(knobs["discretization"]))
        self.period = 1.0 / cfg.rate
        self.estimator = Estimator(cfg, params, SimRig.write_delay_samples)
        self.law = controller.make_controller(controller_params(cfg, code, self.period,
                                                                params.cart_pole))
        # Coulomb friction is not in the linear model, nor is its compensation.
        self.compensation = Compensation(params)
        model = (self.estimator.model,) if self.estimator.model is not None else ()
        self.parts = (self.estimator.pole, self.estimator.cart, *model, self.law)

    def state(self) -> np.ndarray:
        return np.array([v for p in self.parts for v in p.get_state()], float)

    def set_state(self, s) -> None:
        i = 0
        for p in self.parts:
            n = len(p.get_state())
            p.set_state(tuple(float(v) for v in s[i:i + n]))
            i += n

    def step(self, theta: float, x: float, t: float) -> float:
        """The force written for readings ``theta`` [rad from upright], ``x`` [m] at ``t``."""
        e = self.estimator
        sample = types.SimpleNamespace(t=t, theta=theta, x=x,
                                       pole_counts=(theta + math.pi) / e.res_pole,
                                       cart_counts=x / e.res_cart)
        th, omega, xh, v = e.update(sample)
        added = self.compensation.force(v, balancing=True)
        force = self.law.step(th, omega, xh, v) + added
        e.applied(force - added)
        return force


def controller_model(method: str, knobs: dict, params, warmup: int = 50):
    """The discrete controller of ``method`` with ``knobs`` (:data:`KNOBS`) linearized at
    upright: ``control.StateSpace`` from the readings ``(theta, x)`` [rad, m] to the force
    written [N], sampled at ``knobs['rate_hz']``.

    Numerically, through the estimators' and the law's ``get_state``/``set_state``: after
    ``warmup`` samples at upright, each state (but the sample times, which only advance) and
    each reading is moved both ways and one sample taken. The step is one encoder count on
    the readings and what one count moves on each state (a secant over the amplitude of the
    quantization: the terminal surfaces' fractional powers have no finite slope at 0). States
    that move nothing (an unused integrator) are dropped.
    """
    import control

    loop = _MasterLaw(method, knobs, params)
    Ts = loop.period
    t0 = 1000.0                          # sample times far from any other state's value
    for k in range(warmup):
        loop.step(0.0, 0.0, t0 + k * Ts)
    s0 = loop.state()
    keep = ~(s0 == t0 + (warmup - 1) * Ts)       # the sample-time entries only advance
    idx = np.flatnonzero(keep)
    t = t0 + warmup * Ts
    quanta = np.array([params.pole_rad_per_count, params.cart_m_per_count])

    def sample(s, y):
        loop.set_state(s)
        force = loop.step(float(y[0]), float(y[1]), t)
        return loop.state()[keep], force

    def derivative(s_plus, s_minus, y_plus, y_minus, h):
        (a, fa), (b, fb) = sample(s_plus, y_plus), sample(s_minus, y_minus)
        return (a - b) / (2 * h), (fa - fb) / (2 * h)

    n = len(idx)
    A, B = np.zeros((n, n)), np.zeros((n, 2))
    C, D = np.zeros((1, n)), np.zeros((1, 2))
    for j in range(2):
        y = np.zeros(2)
        y[j] = quanta[j]
        B[:, j], D[0, j] = derivative(s0, s0, y, -y, quanta[j])
    steps = np.abs(B) @ quanta
    for j, i in enumerate(idx):
        h = steps[j] if steps[j] > 0 else 1e-6 * max(1.0, abs(s0[i]))
        e = np.zeros_like(s0)
        e[i] = h
        A[:, j], C[0, j] = derivative(s0 + e, s0 - e, (0, 0), (0, 0), h)
    # Drop states that move neither the force nor another state (repeatedly).
    live = np.ones(n, bool)
    while True:
        off = A[np.ix_(live, live)] - np.diag(np.diag(A[np.ix_(live, live)]))
        dead = (np.abs(off).sum(0) == 0) & (C[0, live] == 0)
        if not dead.any():
            break
        live[np.flatnonzero(live)[dead]] = False
    return control.ss(A[np.ix_(live, live)], B[live], C[:, live], D, Ts)


def _note(method: str, knobs: dict) -> str:
    """Why the prediction does not apply to this level ("" when it does)."""
    gains = design_gains(method, knobs["design"])
    if method == "astdtsmc" and knobs["discretization"] == 1 and not gains.get("phi_st", 0.0):
        return ("not predicted: the paper's super-twisting term (phi_st = 0) has infinite gain "
                "at S1 = 0, a relay-like limit cycle (describing function), not noise")
    return ""


def predict(method: str, knobs: dict) -> dict:
    """What the linearized sampled loop predicts for ``method`` at ``knobs``, the quantizers as
    additive white noise of variance ``q^2/12`` on each encoder reading.

    The loop: :func:`controller_model` in positive feedback with :func:`plant_model` (the
    calibrated rig as the master knows it, the encoders at ``encoder_scale``, delayed ``1 +
    extra_delay_samples`` samples), closed with ``control.feedback``; the force's one-sided
    PSD ``2 Ts sum_i |T_i|^2 q_i^2 / 12`` from the noise-to-force transfer functions ``T_i``.

    Returns
    -------
    dict
        ``predicted_hz``, the PSD's peak above 2 Hz [Hz], and ``predicted_rms_n``, its RMS
        above 2 Hz [N] (NaN when the linearized loop is unstable or the prediction does not
        apply); ``mode_hz`` and ``mode_abs_z``, the frequency [Hz] and ``|z|`` of the
        closed loop's least damped oscillatory pole above 2 Hz (``|z| >= 1``: the linear loop
        oscillates by itself there, a limit cycle that the nonlinearities bound); and
        ``prediction``, "" or why the numbers do not apply (or what they leave out).
    """
    import control

    note = _note(method, knobs)
    nan = dict.fromkeys(PREDICTION_FIELDS[:-1], math.nan)
    if note:
        return {**nan, "prediction": note}
    params = rig_study.calibrated_rig(knobs)
    K = controller_model(method, knobs, params)
    Ts = K.dt
    from cartpole.hil.rigs.sim import SimRig

    P = plant_model(params, Ts, SimRig.write_delay_samples + int(knobs["extra_delay_samples"]))
    T = control.feedback(K, P, sign=1)           # readings' noise -> force written
    poles = T.poles()
    fz = np.abs(np.angle(poles)) / (2 * math.pi * Ts)
    osc = fz > FORCE_CUTOFF_HZ
    out = dict(nan)
    if osc.any():
        k = np.flatnonzero(osc)[np.argmax(np.abs(poles[osc]))]
        out.update(mode_hz=float(fz[k]), mode_abs_z=float(abs(poles[k])))
    notes = []
    if float(np.max(np.abs(poles))) > 1.0 + 1e-9:
        notes.append(f"the linearized loop is unstable (largest abs(z) "
                     f"{float(np.max(np.abs(poles))):.5f}): a self-sustained oscillation, "
                     "its amplitude set by the nonlinearities, not by the noise")
    else:
        nyquist = 0.5 / Ts
        # 0.01 Hz apart up to 100 Hz, where the cycles are; coarser above, for the RMS
        freqs = np.unique(np.concatenate([np.arange(FORCE_CUTOFF_HZ, min(100.0, nyquist), 0.01),
                                          np.linspace(min(100.0, nyquist), nyquist, 2000)]))
        resp = np.asarray(T.frequency_response(2 * math.pi * freqs).complex)
        resp = resp.reshape(2, len(freqs))
        variance = np.array([params.pole_rad_per_count, params.cart_m_per_count]) ** 2 / 12
        density = 2 * Ts * (np.abs(resp) ** 2 * variance[:, None]).sum(0)
        out.update(predicted_hz=float(freqs[np.argmax(density)]),
                   predicted_rms_n=float(math.sqrt(np.trapezoid(density, freqs))))
    if (knobs["coulomb_scale"], knobs["coulomb_compensation"]) != (
            BASELINE["coulomb_scale"], BASELINE["coulomb_compensation"]):
        notes.append("Coulomb friction and its compensation are not in the linear model: the "
                     "baseline's prediction")
    law = controller.preset(method, **design_gains(method, knobs["design"]))
    if method != "lqr" and min(law.gamma1, law.gamma2) < 1:
        notes.append("terminal surfaces linearized as secants over one count")
    out["prediction"] = "; ".join(notes)
    return out


# ---- the study on Dask, its table and its figure ---------------------------------------

TASK = ("cartpole.studies.limit_cycle", "run_case")
SPECTRA = "spectra"       # DIR/spectra/METHOD.csv, METHOD_model.csv: the force PSDs kept


def _failed(run: dict, reason: str) -> dict:
    row = {k: run[k] for k in ("run", "method", "factor", "level", *KNOBS)}
    row.update(dict.fromkeys((*METRICS, *PREDICTION_FIELDS[:-1]), math.nan), balanced=False,
               balance_start_s=math.nan, prediction="", stop_reason=reason[:500])
    return row


def run_limit_cycle(study: LimitCycleStudy, out, workers: int | None = None,
                    scheduler: str | None = None, resume: bool = False,
                    controller_fmu=paths.CONTROLLER_FMU, progress=True) -> dict:
    """Run ``study`` into ``out`` on Dask (:func:`cartpole.studies.sweep.run_on_cluster`, the
    rig study's :func:`~cartpole.studies.rig_study.run_case` for each run); returns
    :func:`summarize`'s tables.

    The workers write each baseline's force spectrum to ``out/spectra/METHOD.csv``: with a
    ``scheduler`` elsewhere, its workers must see ``out`` at the same path.
    """
    from cartpole.cosim.describe import check_fmu
    from cartpole.studies import sweep

    out = Path(out)
    check_fmu(controller_fmu, "controller")
    sweep.check_workers(workers)
    runs = study.runs()
    for r in runs:
        suffix = PSD_ROWS.get((r["factor"], r["level"]))
        if suffix is not None:
            r["spectrum"] = str((out / SPECTRA / f"{r['method']}{suffix}.csv").resolve())
    check_folder(out, "out")
    with folder_lock(out, "out"):        # the runs and the pages: one study at a time
        sweep.run_on_cluster(runs, asdict(study), out, RESULT_FIELDS,
                             {sweep.FMU_FILES[0]: controller_fmu}, workers=workers,
                             scheduler=scheduler, resume=resume, progress=progress,
                             desc="limit-cycle", task=TASK, failed=_failed, names=IDENTITY,
                             numbers=NUMBERS)
        return summarize(out, study)


_TYPES = {"run": int, "balanced": lambda c: c == "True",
          **{k: float for k in (*NUMBERS, "balance_start_s", *METRICS,
                                *PREDICTION_FIELDS[:-1])}}


def read_results(path) -> list[dict]:
    """The rows of a limit-cycle study's ``results.csv``, typed, in run order."""
    return sorted(read_rows(path, _TYPES), key=lambda r: r["run"])


def _fmt(v, digits: int = 3) -> str:
    if isinstance(v, float):
        return f"{v:.{digits}g}" if math.isfinite(v) else "-"
    return str(v)


def _mode(row) -> str:
    if not math.isfinite(row["mode_hz"]):
        return "-"
    return f"{row['mode_hz']:.3g} Hz, abs(z) {row['mode_abs_z']:.4f}"


def markdown(rows: list[dict], study: LimitCycleStudy) -> str:
    """The table per method: each factor level's simulated limit cycle (``u_dominant_hz``,
    ``u_rms_above_2hz_n``, ``u_peak_to_peak_n``, ``theta_std_deg``) beside the linearized
    loop's prediction (:func:`predict`), and the levels a method skips with the reason."""
    lines = []
    by_key = {(r["method"], r["factor"], r["level"]): r for r in rows}
    for method in study.methods:
        lines += [f"## {method}", "",
                  "| factor | level | frequency [Hz] | RMS above 2 Hz [N] | peak-to-peak [N] "
                  "| theta std [deg] | predicted frequency [Hz] | predicted RMS above 2 Hz [N] "
                  "| least damped mode | note |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---|---|"]
        for entry in factor_table([method]):
            key = (method, entry["factor"], entry["level"])
            head = f"| {entry['factor']} | {entry['level']} |"
            if entry["skip"]:
                lines.append(f"{head} | | | | | | | skipped: {entry['skip']} |")
                continue
            r = by_key.get(key)
            if r is None:
                lines.append(f"{head} | | | | | | | not run yet (--resume) |")
                continue
            note = r["prediction"]
            if not r["balanced"]:
                note = f"did not balance: {r['stop_reason']}" + (f"; {note}" if note else "")
            note = note.replace("|", "/")          # a cell of its own
            lines.append(f"{head} {_fmt(r['u_dominant_hz'])} | {_fmt(r['u_rms_above_2hz_n'])} | "
                         f"{_fmt(r['u_peak_to_peak_n'])} | {_fmt(r['theta_std_deg'])} | "
                         f"{_fmt(r['predicted_hz'])} | {_fmt(r['predicted_rms_n'])} | "
                         f"{_mode(r)} | {note} |")
        lines.append("")
    return "\n".join(lines)


def write_force_psd(out, methods) -> Path:
    """``out/force_psd.csv`` from the spectra the study kept (``out/spectra/METHOD.csv``, each
    baseline's; ``METHOD_model.csv``, each method with the presets' model filter), 0 to
    :data:`PSD_MAX_HZ`: ``freq_hz``, then per method of ``controller.METHODS`` a column
    ``psd_METHOD`` and ``psd_METHOD_model`` [N^2/Hz] (nan for one the study did not run or
    that never balanced)."""
    out = Path(out)
    spectra = {}
    for m in methods:
        for suffix in PSD_ROWS.values():
            path = out / SPECTRA / f"{m}{suffix}.csv"
            if path.exists() and path.stat().st_size:
                data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
                if len(data):
                    spectra[m + suffix] = data
    freqs = next(iter(spectra.values()))[:, 0] if spectra else np.empty(0)
    freqs = freqs[freqs <= PSD_MAX_HZ]
    names = [m + suffix for m in controller.METHODS for suffix in PSD_ROWS.values()]
    lines = [",".join(("freq_hz", *(f"psd_{n}" for n in names)))]
    for i, f in enumerate(freqs):
        cells = [repr(float(f))]
        for n in names:
            data = spectra.get(n)
            ok = data is not None and i < len(data) and data[i, 0] == f
            cells.append(repr(float(data[i, 1])) if ok else "nan")
        lines.append(",".join(cells))
    target = out / "force_psd.csv"
    write_text(target, "\n".join(lines) + "\n")
    return target


def plot_force_psd(csv_path, png_path) -> dict:
    """``png_path``: the force PSD of each method, all methods on one log axis, 0 to
    :data:`PSD_MAX_HZ`: the baselines (the kinematic Kalman filter: the limit cycle) above,
    the presets' model filter (the cure) below, on the same scale; drawn from ``csv_path``
    (:func:`write_force_psd`) and nothing else. Returns ``{column suffix: (freqs, psd)}``
    (``"lqr"``, ``"lqr_model"``, ...) as the figure's lines hold them."""
    from cartpole.results.csvio import read_columns
    from cartpole.results.plotting import figure

    cols = read_columns(csv_path)
    freqs = np.asarray(cols["freq_hz"], float)
    drawn = {}
    panels = ((BASELINE_ROW, "", "baseline: the kinematic Kalman filter"),
              (MODEL_ROW, "_model", "the presets: the force-model filter"))
    with figure(png_path, 110, 2, 1, figsize=(8, 7), sharex=True, sharey=True) as (fig, axes):
        for ax, (_, suffix, label) in zip(axes, panels):
            for m in controller.METHODS:
                y = np.asarray(cols[f"psd_{m}{suffix}"], float)
                if not len(y) or not np.isfinite(y).any():
                    continue
                line, = ax.semilogy(freqs, y, label=m, lw=1)
                drawn[m + suffix] = (np.asarray(line.get_xdata(), float),
                                     np.asarray(line.get_ydata(), float))
            ax.set_xlim(0, PSD_MAX_HZ)
            ax.set_ylabel("force PSD [N^2/Hz]")
            ax.set_title(label, fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            if ax.get_lines():
                ax.legend(fontsize=8)
        axes[-1].set_xlabel("frequency [Hz]")
        fig.suptitle(f"Applied force on the calibrated sim rig at 1 kHz, catch preset (Welch, "
                     f"{PSD_SEGMENT_S:g} s segments, from {SETTLE_S:g} s after the catch)",
                     fontsize=9)
        fig.tight_layout()
    return drawn


def summarize(out, study: LimitCycleStudy) -> dict:
    """Writes ``limit_cycle.md``, ``force_psd.csv``, ``force_psd.png`` and the columns' CSVW
    metadata from ``results.csv`` and the spectra kept (:data:`PSD_ROWS`); returns ``{"rows": rows,
    "psd": what the figure drew}``."""
    out = Path(out)
    rows = read_results(out / "results.csv")
    write_metadata(out, {"results.csv": LIMIT_CYCLE, "force_psd.csv": FORCE_PSD})
    csv_path = write_force_psd(out, study.methods)
    drawn = plot_force_psd(csv_path, out / "force_psd.png")
    write_text(out / "limit_cycle.md",
        page_header(f"cartpole limit-cycle --methods {','.join(study.methods)} "
                    f"--stop-time {study.stop_time:g}",
                    "DIR/limit_cycle.md") + "\n"
        "# The limit cycle, one factor at a time\n\n"
        f"Each method's catch preset on the calibrated sim rig (virtual clock, {study.stop_time:g} s "
        "a run), one factor switched at a time from the baseline (1 kHz, the kinematic Kalman "
        "filter designed for 2 counts of noise, the DAQ's one-sample delay, the preset's "
        "gains; the presets themselves run the model filter, the row \"estimator: model "
        "filter\"). "
        f"Simulated: over the balanced stretch from {SETTLE_S:g} s after the catch, the applied "
        f"force's dominant frequency above {FORCE_CUTOFF_HZ:g} Hz, its RMS above it, its "
        "peak-to-peak and the angle's standard deviation. Predicted: the linearized sampled "
        "loop with each encoder's quantization as white noise of variance q^2/12 "
        "(cartpole.studies.limit_cycle.predict); the least damped mode is the closed loop's "
        "oscillatory pole of largest abs(z) above 2 Hz (abs(z) > 1: the linear loop "
        "oscillates by itself).\n\n" + markdown(rows, study)
        + "\n![The force PSD of each method: the baseline (kinematic Kalman filter) above, the "
        "presets' model filter below](force_psd.png)\n")
    return {"rows": rows, "psd": drawn}
