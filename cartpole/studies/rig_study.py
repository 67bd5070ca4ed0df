"""The rig study: every method on the sim rig over rig variants, on Dask.

    cartpole rig-study --out DIR [--variants 16] [--workers 2]

A run is one ``cartpole hil --rig sim --clock virtual`` experiment through the very
controller FMU, at one loop rate, on one variant of the rig: its masses and pole
length off the calibrated values by up to +-20 %, its friction (viscous and Coulomb,
cart and pivot) scaled by 0.5 to 2, its encoders off by up to 2 counts of noise, its
loop at 200, 250, 500 or 1000 Hz. The
master knows only the calibrated rig (its back-EMF and friction compensation and the
encoders' resolution), as on a bench. Variant 0 is the calibrated rig at 1 kHz; the
others are drawn at random (seeded) from those ranges, the same for every method and
preset, so the methods meet the same rigs.

Each run is scored from its log by :func:`balance_quality`
(:mod:`cartpole.results.balance`, which the HIL summary reads too). Over the balanced
stretch, which starts :data:`SETTLE_S` after the FMU took over (the catch or the swing-up's
handover): the force's RMS above 2 Hz, its dominant frequency and its peak-to-peak, the
angle's standard deviation, the force's sign changes, its RMS above its 20 ms moving
average, its share at the force limit, its TV per second and its RMS above 50 Hz; over the
balancing, the IAE of the angle; over the whole run, the largest cart excursion. ``DIR/results.csv``
holds a row per run (``--resume`` goes on after an interruption), ``DIR/table.md``
the table per preset and method, ``DIR/rig_study.md`` the report with its verdict on
the paper's experimental claim, and ``DIR/rig_study.png`` its figure.
"""
from __future__ import annotations

import dataclasses
import json
import math
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import controller
from controller.estimators import NOISE_COUNTS

from cartpole.cosim import paths
from cartpole.errors import InvalidValueError
from cartpole.results.columns import Column, Table, write_metadata
from cartpole.results.csvio import read_rows
from cartpole.results.outputs import check_folder, count_text, folder_lock, page_header, write_text
from cartpole.results.records import PSD_SEGMENT_S
from cartpole.results.plotting import figure
from cartpole.results.balance import (FORCE_CUTOFF_HZ, MA_WINDOW_S, METRICS, MIN_STRETCH_S,
                                      SETTLE_S, balance_quality)

__all__ = ["VARIANT_AXES", "RANGES", "RATES_HZ", "EDGE_RIGS", "SETTLE_S", "MA_WINDOW_S",
           "TARGETS", "RESULT_FIELDS", "RESULT_COLUMNS", "RIG_STUDY", "METRICS", "RUN_OPTIONS",
           "RigStudy", "calibrated_rig",
           "rig_variant", "balance_quality", "meets_targets", "targets_met", "run_case", "run_rig_study",
           "summarize", "verdict"]

# A run's rig: scales of the calibrated rig's figures, its encoder noise and the loop rate.
VARIANT_AXES = ("m_p_scale", "m_c_scale", "L_scale", "friction_scale", "noise_counts",
                "rate_hz")
RANGES = {"m_p_scale": (0.8, 1.2), "m_c_scale": (0.8, 1.2), "L_scale": (0.8, 1.2),
          "friction_scale": (0.5, 2.0), "noise_counts": (0, 2), "rate_hz": (200.0, 1000.0)}
RATES_HZ = (200.0, 250.0, 500.0, 1000.0)   # the loop rates drawn: round ones, as rigs run
NOMINAL = {"m_p_scale": 1.0, "m_c_scale": 1.0, "L_scale": 1.0, "friction_scale": 1.0,
           "noise_counts": 0, "rate_hz": 1000.0}
# The calibrated rig with one figure at the edge of its range, after the drawn variants:
# twice and half the friction, a 500 Hz loop.
EDGE_RIGS = ({"friction_scale": 2.0}, {"friction_scale": 0.5}, {"rate_hz": 500.0})
# The targets for a force a rig can take, over the balanced stretch (from SETTLE_S after the
# FMU took over): issue 22's for every method, the force's oscillation above FORCE_CUTOFF_HZ
# and its swing (a 9 Hz limit cycle passes the moving average and changes sign only twice a
# cycle), then issue 14's.
TARGETS = {"u_rms_above_2hz_n": 0.6, "u_peak_to_peak_n": 4.0, "at_limit_share": 0.0,
           "sign_change_share": 0.05, "u_rms_above_ma_n": 0.5,
           "max_abs_theta_last10_deg": 1.0, "max_abs_x_m": 0.25}
RESULT_FIELDS = ("run", "preset", "method", "gains", "estimator", "variant", *VARIANT_AXES,
                 "balanced", "balance_start_s", *METRICS, "overruns", "lateness_p99_us",
                 "stop_reason")
# What the wall clock adds to a real-clock study's table (the worst run's).
TIMING = ("overruns", "lateness_p99_us")
# The rig study's force figures: over the balanced stretch (cartpole.results.balance), which
# the table's notes define.
_STRETCH = "over the balanced stretch"

RESULT_COLUMNS = {
    "run": ("1", "run number within the study"),
    "preset": ("", "the rig experiment: catch or swingup (cartpole.hil.presets)"),
    "method": ("", "control law"),
    "gains": ("", "the gains it ran over the method's paper preset and the rig's model, as JSON; "
                  "{} for the method's rig gains (cartpole.hil.presets.RIG_METHOD_GAINS), a "
                  "candidate's in a tuning study; its key swingup: the swing-up settings it ran "
                  "over the preset's (cartpole rig-tune --stage pump); its key "
                  "coulomb_compensation: the master's share of the rig's Coulomb friction "
                  "(cartpole rig-tune --stage coulomb)"),
    "estimator": ("", "where the laws' states came from (controller.estimators: difference, "
                      "kalman or model)"),
    "variant": ("1", "rig variant; 0 is the calibrated rig at 1 kHz, the same variants for "
                     "every method and preset"),
    "m_p_scale": ("1", "the rig's pole mass over the calibrated one"),
    "m_c_scale": ("1", "the rig's cart mass over the calibrated one"),
    "L_scale": ("1", "the rig's pole length over the calibrated one"),
    "friction_scale": ("1", "the rig's friction (cart viscous and Coulomb, pivot) over the "
                            "calibrated one"),
    "noise_counts": ("1", "encoder noise: each reading off by up to this many counts"),
    "rate_hz": ("Hz", "loop rate"),
    "balanced": ("", "True when the run lasted its whole duration and ended balanced "
                     "(the HIL summary's duration_reached and balanced)"),
    "balance_start_s": ("s", "when the FMU took over (0 for the catch); empty if never"),
    "u_rms_above_2hz_n": ("N", f"RMS of the applied force's content above {FORCE_CUTOFF_HZ:g} "
                               f"Hz (one-sided spectrum, mean removed), {_STRETCH}"),
    "u_dominant_hz": ("Hz", f"frequency of the applied force's largest spectral peak above "
                            f"{FORCE_CUTOFF_HZ:g} Hz (Welch, {PSD_SEGMENT_S:g} s segments), "
                            f"{_STRETCH}"),
    "u_peak_to_peak_n": ("N", f"largest minus smallest applied force, {_STRETCH}"),
    "theta_std_deg": ("deg", f"standard deviation of theta, {_STRETCH}"),
    "sign_change_share": ("1", "share of samples whose force has the other sign than the "
                               f"sample before, {_STRETCH}"),
    "u_rms_above_ma_n": ("N", f"RMS of the applied force minus its {MA_WINDOW_S * 1e3:g} ms "
                              f"moving average, {_STRETCH}"),
    "at_limit_share": ("1", f"share of samples at the force limit, {_STRETCH}"),
    "u_tv_per_s": ("N/s", f"total variation of the applied force per second, {_STRETCH}"),
    "u_rms_above_50hz": ("N", f"RMS of the applied force's content above 50 Hz, {_STRETCH}"),
    "iae_theta_deg_s": ("deg s", "integral of |theta| over the balancing"),
    "max_abs_x_m": ("m", "largest |x| over the run"),
    "max_abs_theta_last10_deg": ("deg", "largest |theta| over the last 10 s of balancing (its "
                                        "second half if that is shorter than 20 s)"),
    "overruns": ("1", "periods the loop started late by more than a period (the HIL summary's; "
                      "0 on the virtual clock)"),
    "lateness_p99_us": ("us", "99th percentile of the loop's lateness (the HIL summary's)"),
    "stop_reason": ("", "why the run ended (the HIL summary's), or why it failed"),
}
RIG_STUDY = Table(
    "rig_study", "Rig study, one row per run",
    "`cartpole rig-study --out DIR`: `DIR/results.csv`, in the order the runs finish",
    tuple(Column(n, *RESULT_COLUMNS[n]) for n in RESULT_FIELDS),
    f"The balanced stretch starts {SETTLE_S:g} s after the FMU took over (the catch "
    "or the swing-up's handover) and runs to the end of the run; its figures are empty "
    f"(NaN) when it is shorter than {MIN_STRETCH_S:g} s. Balancing figures are empty "
    "for a run that never balanced; a run that failed has every figure empty and its "
    "reason in `stop_reason`.")
# A run's identity on --resume: these as text, VARIANT_AXES as numbers.
IDENTITY = ("preset", "method", "gains", "estimator")
PRESET_NAMES = ("catch", "swingup")
# A tuning candidate's keys that set the master, not the law: the swing-up's settings and
# handover window, the master's share of the rig's Coulomb friction.
MASTER_KEYS = ("swingup", "coulomb_compensation")
# What else a run may set (the limit-cycle study's factors, cartpole.studies.limit_cycle), each
# absent from the rig study's runs and then at this default: the encoders' resolution over the
# calibrated one's, finer by this factor (the master knows it too); the cart's Coulomb friction
# over the calibrated one (the physics alone); the sim rig's actuator delay beyond the DAQ's
# one sample; the encoder noise the Kalman filter is designed for [counts]; the FMU's
# discretization code (2: ASTDTSMC's implicit super-twisting); the master's share of the rig's
# Coulomb friction (None: the preset's).
RUN_OPTIONS = {"encoder_scale": 1, "coulomb_scale": 1.0, "extra_delay_samples": 0,
               "kalman_noise_counts": NOISE_COUNTS, "discretization": 1,
               "coulomb_compensation": None}


@dataclass
class RigStudy:
    """A rig study; every field is checked on construction (ValueError naming it).

    Parameters
    ----------
    methods : list of str
        Of ``controller.METHODS``.
    presets : list of str
        ``catch`` and/or ``swingup`` (:mod:`cartpole.hil.presets`).
    variants : int
        Rig variants drawn besides the calibrated one (variant 0).
    edge_rigs : bool
        The :data:`EDGE_RIGS` too, after the drawn variants.
    rate : float or None
        Every drawn variant's loop rate [Hz] (None: drawn from :data:`RATES_HZ`).
    seed : int
        Of the variants' draw; a run's sim-rig seed is its variant number.
    duration_catch, duration_swingup : float
        Each run's length [s].
    clock : str
        ``virtual`` (as fast as it computes) or ``real`` (the wall clock, as on a bench:
        the host's stalls count; run it with one worker on a quiet machine).
    estimator : str or None
        Where the laws' velocities come from (``controller.estimators.ESTIMATORS``); None:
        each preset's own (:attr:`cartpole.hil.presets.Preset.estimator`).
    candidates : dict
        ``{method: [gains, ...]}``: a tuning study. Each method runs each of its candidate
        gains (over its paper preset and the rig's model) on every variant instead of its rig
        gains (:data:`cartpole.hil.presets.RIG_METHOD_GAINS`). A candidate's key
        ``"swingup"`` holds swing-up settings over the preset's (a study of the swing-up
        preset alone), its key ``"coulomb_compensation"`` the master's share of the rig's
        Coulomb friction instead of the preset's; with no other key the method keeps its
        rig gains.
    """

    methods: list = field(default_factory=lambda: list(controller.METHODS))
    presets: list = field(default_factory=lambda: list(PRESET_NAMES))
    variants: int = 16
    edge_rigs: bool = False
    rate: float | None = None
    seed: int = 0
    duration_catch: float = 30.0
    duration_swingup: float = 60.0
    clock: str = "virtual"
    estimator: str | None = None
    candidates: dict = field(default_factory=dict)

    def __post_init__(self):
        from controller.estimators import MASTER_ESTIMATORS as ESTIMATORS

        from cartpole.hil.presets import check_coulomb_compensation

        if self.estimator is not None and self.estimator not in ESTIMATORS:
            raise InvalidValueError(f"estimator={self.estimator!r} is not allowed: choose one "
                                    f"of {', '.join(ESTIMATORS)}")
        if not isinstance(self.candidates, dict):
            raise InvalidValueError(f"candidates={self.candidates!r} is not allowed: give "
                                    "{method: [gains, ...]}")
        for m, grid in self.candidates.items():
            if m not in self.methods or not isinstance(grid, list) or not grid or not all(
                    isinstance(g, dict) for g in grid):
                raise InvalidValueError(f"candidates of {m!r} are not allowed: give a "
                                        "non-empty list of gain dicts for a method of the study")
            for g in grid:
                try:
                    gains = {k: v for k, v in g.items() if k not in MASTER_KEYS}
                    controller.preset(m, **gains)
                    controller.check_used(m, gains, strict=True)    # one the law ignores
                    if "coulomb_compensation" in g:
                        check_coulomb_compensation(g["coulomb_compensation"])
                except (TypeError, ValueError) as exc:
                    raise InvalidValueError(f"candidate {g!r} of {m}: {exc}") from None
                if "swingup" in g:
                    _check_swingup_candidate(g["swingup"], self.presets)
        for name, allowed in (("methods", controller.METHODS), ("presets", PRESET_NAMES)):
            values = getattr(self, name)
            if not isinstance(values, (list, tuple)) or not values or any(
                    v not in allowed for v in values) or len(set(values)) < len(values):
                raise InvalidValueError(f"{name}={values!r} is not allowed: give each of "
                                        f"{', '.join(allowed)} at most once")
        if self.clock not in ("virtual", "real"):
            raise InvalidValueError(f"clock={self.clock!r} is not allowed: choose virtual or real")
        if not isinstance(self.edge_rigs, bool):
            raise InvalidValueError(f"edge_rigs={self.edge_rigs!r} is not allowed: True or False")
        rate = self.rate
        if rate is not None and (isinstance(rate, bool) or not isinstance(rate, (int, float))
                                 or not (math.isfinite(rate) and 100 <= rate <= 5000)):
            raise InvalidValueError(f"rate={self.rate!r} is not allowed: a loop rate in "
                                    "[100, 5000] Hz, or None to draw it")
        for name in ("variants", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 100_000:
                raise InvalidValueError(f"{name}={v!r} is not allowed: a whole number 0-100000")
        for name in ("duration_catch", "duration_swingup"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and SETTLE_S + MIN_STRETCH_S < v <= 3600):
                # shorter, not even a catch from the start has a balanced stretch to judge
                raise InvalidValueError(f"{name}={v!r} is not allowed: seconds in "
                                        f"({SETTLE_S + MIN_STRETCH_S:g}, 3600]")

    def variant_points(self) -> list[dict]:
        """Variant 0 (the calibrated rig at 1 kHz), ``variants`` drawn at random, then the
        :data:`EDGE_RIGS` if ``edge_rigs``."""
        rng = np.random.default_rng(self.seed)
        points = [dict(NOMINAL)]
        for _ in range(self.variants):
            lo, hi = RANGES["friction_scale"]
            sizes = {a: float(rng.uniform(*RANGES[a])) for a in ("m_p_scale", "m_c_scale",
                                                                 "L_scale")}
            drawn_rate = float(rng.choice(RATES_HZ))       # drawn always: the same rigs
            points.append({
                **sizes, "rate_hz": drawn_rate if self.rate is None else float(self.rate),
                # friction: as likely halved as doubled
                "friction_scale": float(math.exp(rng.uniform(math.log(lo), math.log(hi)))),
                "noise_counts": int(rng.integers(RANGES["noise_counts"][0],
                                                 RANGES["noise_counts"][1] + 1))})
        if self.edge_rigs:
            points += [{**NOMINAL, **edge} for edge in EDGE_RIGS]
        return points

    def runs(self) -> list[dict]:
        """Every run, in a fixed order: preset, method, variant."""
        out = []
        points = self.variant_points()
        from cartpole.hil.presets import PRESETS

        for preset in self.presets:
            estimator = self.estimator or PRESETS[preset].estimator
            for method in self.methods:
                for gains in self.candidates.get(method, [{}]):
                    text = json.dumps(gains, sort_keys=True)
                    for k, p in enumerate(points):
                        out.append({"run": len(out), "preset": preset, "method": method,
                                    "gains": text, "estimator": estimator, "variant": k,
                                    **p})
        return out

    def duration(self, preset: str) -> float:
        return self.duration_catch if preset == "catch" else self.duration_swingup


def _check_swingup_candidate(swing, presets) -> None:
    """A tuning candidate's ``"swingup"``: settings of the swing-up law and, of
    :data:`cartpole.hil.presets.HANDOVER_FIELDS`, the handover window."""
    from cartpole.hil.presets import HANDOVER_FIELDS, PRESETS
    from controller.swingup import check_settings

    if list(presets) != ["swingup"]:
        raise InvalidValueError(f"swing-up settings {swing!r} are not allowed with presets="
                                f"{presets!r}: a study of the swingup preset alone")
    if not isinstance(swing, dict) or not swing:
        raise InvalidValueError(f"swing-up settings {swing!r} are not allowed: give a "
                                "non-empty dict over the swingup preset's")
    law = {k: v for k, v in swing.items() if k not in HANDOVER_FIELDS}
    window = {k: v for k, v in swing.items() if k in HANDOVER_FIELDS}
    try:
        check_settings({**PRESETS["swingup"].swingup, **law})
        dataclasses.replace(PRESETS["swingup"], **window)     # the Preset checks its window
    except ValueError as exc:
        raise InvalidValueError(f"candidate {{'swingup': {swing!r}}}: {exc}") from None


def calibrated_rig(run: dict):
    """The rig as the master knows it in ``run``: the calibrated IP02, its encoders finer by
    the run's ``encoder_scale`` (:data:`RUN_OPTIONS`; 1: as they are)."""
    from plant.rig import RigParams

    base = RigParams()
    scale = run.get("encoder_scale", RUN_OPTIONS["encoder_scale"])
    if scale == 1:
        return base
    return dataclasses.replace(base, pole_counts_per_rev=int(base.pole_counts_per_rev * scale),
                               cart_m_per_count=base.cart_m_per_count / scale)


def rig_variant(run: dict):
    """The rig as it really is in ``run`` (:data:`VARIANT_AXES`, and the Coulomb friction's
    ``coulomb_scale`` of :data:`RUN_OPTIONS`), from the calibrated one
    (:func:`calibrated_rig`)."""
    base = calibrated_rig(run)
    cp, f = base.cart_pole, run["friction_scale"]
    coulomb = f * run.get("coulomb_scale", RUN_OPTIONS["coulomb_scale"])
    return dataclasses.replace(
        base, cart_pole=dataclasses.replace(cp, m_p=cp.m_p * run["m_p_scale"],
                                            m_c=cp.m_c * run["m_c_scale"],
                                            L=cp.L * run["L_scale"]),
        B_eq=base.B_eq * f, F_coulomb=base.F_coulomb * coulomb, B_p=base.B_p * f)


def targets_met(row: dict) -> int:
    """How many of :data:`TARGETS` a run meets (0 if it did not balance)."""
    return sum(math.isfinite(row[k]) and row[k] <= bound
               for k, bound in TARGETS.items()) if row["balanced"] else 0


def meets_targets(row: dict) -> bool:
    """A balanced run whose force and excursions meet every one of :data:`TARGETS`."""
    return targets_met(row) == len(TARGETS)


def _failed(run: dict, reason: str) -> dict:
    row = {k: run[k] for k in ("run", *IDENTITY, "variant", *VARIANT_AXES)}
    row.update(dict.fromkeys(METRICS, math.nan), balanced=False, balance_start_s=math.nan,
               overruns=math.nan, lateness_p99_us=math.nan, stop_reason=reason[:500])
    return row


def run_case(run: dict, study_dict: dict, fmus, on_log=None) -> dict:
    """One run on a worker (with its :class:`cartpole.studies.sweep.WorkerFMUs`): the
    scored row; never raises.

    ``run`` holds the keys of :meth:`RigStudy.runs` and may hold those of
    :data:`RUN_OPTIONS`. ``on_log(cols)``, if given, gets the log's columns
    (:func:`cartpole.hil.master.read_log`) before the log is deleted; what it raises fails
    the run as any error does."""
    from cartpole.hil.master import HilConfig, read_log, run_hil
    from cartpole.hil.presets import HANDOVER_FIELDS, PRESETS, RIG_MODEL, gains_for
    from cartpole.hil.rig import RealClock, VirtualClock
    from cartpole.hil.rigs.sim import SimRig

    study = RigStudy(**study_dict)
    option = {k: run.get(k, v) for k, v in RUN_OPTIONS.items()}
    try:
        code = controller.METHODS.index(run["method"]) + 1
        preset = PRESETS[run["preset"]]
        candidate = json.loads(run["gains"])
        swing = candidate.pop("swingup", None)
        coulomb = candidate.pop("coulomb_compensation", None)
        # A tuning run's gains over the rig's model, else the method's rig gains.
        gains = {**RIG_MODEL, **candidate} if candidate else gains_for(preset, code)
        preset = dataclasses.replace(preset, method=code, gains=gains)
        if coulomb is not None:          # a tuning run's share of the Coulomb friction
            preset = dataclasses.replace(preset, coulomb_compensation=coulomb)
        if swing:                        # a tuning run's swing-up settings over the preset's
            window = {k: swing.pop(k) for k in list(swing) if k in HANDOVER_FIELDS}
            preset = dataclasses.replace(preset, swingup={**preset.swingup, **swing}, **window)
        with tempfile.TemporaryDirectory(prefix="cartpole_rig_study_") as folder:
            log = Path(folder) / "run.csv"
            cfg = HilConfig(rig="sim", controller=fmus.paths()[0], preset=preset,
                            method=code, rate=run["rate_hz"],
                            duration=study.duration(run["preset"]), log=str(log),
                            clock=study.clock, plots=False, seed=run["variant"],
                            estimator=run["estimator"],
                            kalman_noise_counts=int(option["kalman_noise_counts"]),
                            discretization=int(option["discretization"]),
                            coulomb_compensation=option["coulomb_compensation"])
            params = calibrated_rig(run)
            clock = RealClock() if study.clock == "real" else VirtualClock()
            rig = SimRig(clock, params, placed=preset.placed, seed=run["variant"],
                         physics_params=rig_variant(run), noise_counts=int(run["noise_counts"]),
                         extra_delay_samples=int(option["extra_delay_samples"]))
            summary = run_hil(cfg, rig=rig)
            cols = read_log(log)
            quality = balance_quality(cols, params.max_force)
            if on_log is not None:
                on_log(cols)
    except Exception as exc:             # recorded, never raised: the study goes on
        return _failed(run, f"{type(exc).__name__}: {exc}")
    row = {k: run[k] for k in ("run", *IDENTITY, "variant", *VARIANT_AXES)}
    row.update(quality, balanced=bool(summary["duration_reached"] and summary["balanced"]),
               overruns=summary["overruns"], lateness_p99_us=summary["lateness_us"]["p99"],
               stop_reason=summary["stop_reason"][:500])
    return row


TASK = ("cartpole.studies.rig_study", "run_case")


def run_rig_study(study: RigStudy, out, workers: int | None = None,
                  scheduler: str | None = None, resume: bool = False,
                  controller_fmu=paths.CONTROLLER_FMU, progress=True,
                  command: str | None = None) -> dict:
    """Run ``study`` into ``out`` on Dask (:func:`cartpole.studies.sweep.run_on_cluster`);
    returns :func:`summarize`'s table. ``command``: what its pages say made them (default:
    the ``cartpole rig-study`` of its fields)."""
    from cartpole.cosim.describe import check_fmu
    from cartpole.studies import sweep

    out = Path(out)
    check_fmu(controller_fmu, "controller")
    sweep.check_workers(workers)
    check_folder(out, "out")
    with folder_lock(out, "out"):        # the runs and the pages: one study at a time
        sweep.run_on_cluster(study.runs(), asdict(study), out, RESULT_FIELDS,
                             {sweep.FMU_FILES[0]: controller_fmu}, workers=workers,
                             scheduler=scheduler, resume=resume, progress=progress,
                             desc="rig-study", task=TASK, failed=_failed,
                             names=IDENTITY, numbers=VARIANT_AXES)
        return summarize(out, study, command)


_TYPES = {"run": int, "variant": int, "balanced": lambda c: c == "True",
          **{k: float for k in (*VARIANT_AXES, "balance_start_s", *METRICS, "overruns",
                                "lateness_p99_us")}}


def read_results(path) -> list[dict]:
    """The rows of a rig study's ``results.csv``, typed, in run order."""
    return sorted(read_rows(path, _TYPES), key=lambda r: r["run"])


def _median(rows, key) -> float:
    values = [r[key] for r in rows if math.isfinite(r[key])]
    return float(np.median(values)) if values else math.nan


def table(rows: list[dict], study: RigStudy) -> list[dict]:
    """Per preset, method and gains (``{}``: the method's rig gains; a tuning study's
    candidates): runs, balanced share, share meeting :data:`TARGETS`, and the medians of
    :data:`METRICS` over the balanced runs."""
    out = []
    for preset in study.presets:
        for method in study.methods:
            for gains in study.candidates.get(method, [{}]):
                text = json.dumps(gains, sort_keys=True)
                mine = [r for r in rows if r["preset"] == preset and r["method"] == method
                        and r["gains"] == text]
                ok = [r for r in mine if r["balanced"]]
                nominal = [r for r in mine if r["variant"] == 0]
                out.append({"preset": preset, "method": method, "gains": text,
                            "runs": len(mine),
                            "nominal_meets": bool(nominal) and all(map(meets_targets, nominal)),
                            "nominal_targets_met": min(map(targets_met, nominal), default=0),
                            "balanced_share": len(ok) / len(mine) if mine else math.nan,
                            "targets_share": (sum(map(meets_targets, mine)) / len(mine)
                                              if mine else math.nan),
                            **{k: _median(ok, k) for k in METRICS},
                            # the host's share, on the wall clock: the worst run's
                            **({k: max((r[k] for r in mine), default=math.nan)
                                for k in TIMING} if study.clock == "real" else {})})
    return out


def best_candidates(entries: list[dict]) -> dict:
    """Per method, a tuning study's best gains, over every preset it ran (the ``rig-tune``
    objective).

    In order: the most of :data:`TARGETS` met on the calibrated rig (variant 0), summed over
    the presets (every one, where a candidate can; otherwise the force bound a candidate
    misses counts against it, not only whether it misses one); then the most runs balanced (the robustness target); then the most meeting every
    target; then the smallest mean over the presets of the median IAE of theta
    (``iae_theta_deg_s``): how close the pole is held, subject to the force's bounds, which
    are targets (its RMS above :data:`FORCE_CUTOFF_HZ`, its peak-to-peak). A candidate with
    no finite IAE comes last among its equals.

    Returns
    -------
    dict
        ``{method: [the winner's entries, one per preset]}``.
    """
    groups = {}
    for e in entries:
        groups.setdefault((e["method"], e["gains"]), []).append(e)
    best = {}
    for (method, _), group in groups.items():
        iae = [e["iae_theta_deg_s"] for e in group]
        iae = float(np.mean(iae)) if all(map(math.isfinite, iae)) else math.inf
        runs = sum(e["runs"] for e in group) or 1
        key = (sum(e["nominal_targets_met"] for e in group),
               sum(e["balanced_share"] * e["runs"] for e in group) / runs,
               sum(e["targets_share"] * e["runs"] for e in group) / runs, -iae)
        if method not in best or key > best[method][0]:
            best[method] = (key, group)
    return {m: group for m, (_, group) in best.items()}


def verdict(entries: list[dict]) -> list[str]:
    """Plain sentences on the paper's experimental claim and on ASTDTSMC against the
    others, from :func:`table`'s entries: each method's median force above
    :data:`FORCE_CUTOFF_HZ` (RMS and dominant frequency) over the runs that balanced."""
    lines = []
    for preset in dict.fromkeys(e["preset"] for e in entries):
        mine = {e["method"]: e for e in entries if e["preset"] == preset}
        a = mine.get("astdtsmc")
        if a is None:
            continue
        holds = a["targets_share"] >= 0.95
        lines.append(
            f"- {preset}: ASTDTSMC balanced {a['balanced_share']:.0%} of the rig variants and "
            f"met every target (no chattering: the force's RMS above {FORCE_CUTOFF_HZ:g} Hz "
            f"<= {TARGETS['u_rms_above_2hz_n']} N, its peak-to-peak <= "
            f"{TARGETS['u_peak_to_peak_n']} N, its sign changes <= "
            f"{TARGETS['sign_change_share']:.0%} of samples, its RMS above its "
            f"{MA_WINDOW_S * 1e3:g} ms moving average <= {TARGETS['u_rms_above_ma_n']} N, no "
            f"sample at the force limit; |theta| <= {TARGETS['max_abs_theta_last10_deg']} deg, "
            f"|x| <= {TARGETS['max_abs_x_m']} m) in {a['targets_share']:.0%}: the paper's "
            f"claim of a chattering-free experiment {'holds' if holds else 'does not hold'} "
            f"over this study's {a['runs']} rig{'s' if a['runs'] != 1 else ''} with quantized "
            f"encoders (it holds where at least 95% meet every target); its median force "
            f"above {FORCE_CUTOFF_HZ:g} "
            f"Hz {_force(a)}.")
        others = sorted((m for m in mine if m != "astdtsmc"),
                        key=lambda m: controller.METHODS.index(m))
        for m in others:
            e = mine[m]
            lines.append(f"  - {m}: balanced {e['balanced_share']:.0%}, met the targets in "
                         f"{e['targets_share']:.0%}; median force above {FORCE_CUTOFF_HZ:g} "
                         f"Hz {_force(e)} against ASTDTSMC's {_force(a)} (over the runs that "
                         "balanced).")
    return lines


def _force(entry: dict) -> str:
    """An entry's median RMS above the cut-off and dominant frequency, in words."""
    return (f"{_fmt(entry['u_rms_above_2hz_n'])} N RMS at {_fmt(entry['u_dominant_hz'])} Hz")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else "n/a"
    return str(v)


def markdown(entries: list[dict]) -> str:
    """:func:`table`'s entries as a Markdown table (with their gains when any are given)."""
    cols = ("preset", "method", *(("gains",) if any(e["gains"] != "{}" for e in entries)
                                  else ()), "runs", "nominal_meets", "nominal_targets_met",
            "balanced_share",
            "targets_share",
            *METRICS, *(k for k in TIMING if entries and k in entries[0]))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for e in entries:
        lines.append("| " + " | ".join(_fmt(e[c]) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def describe_rigs(study: RigStudy) -> str:
    """The study's rigs and clock, in words."""
    parts = ["variant 0 the calibrated rig at 1 kHz"]
    if study.variants:
        rate = ("each at " + f"{study.rate:g} Hz" if study.rate is not None else
                "each loop's rate drawn from " + ", ".join(f"{r:g}" for r in RATES_HZ) + " Hz")
        parts.append(f"{count_text(study.variants, 'variant')} drawn (seed {study.seed}; {rate})")
    if study.edge_rigs:
        parts.append("then the calibrated rig with twice the friction, with half, and at "
                     "500 Hz")
    clock = ("the virtual clock" if study.clock == "virtual" else
             "the real clock (the worst run's overruns and p99 lateness in the table)")
    return "; ".join(parts) + f"; on {clock}"


def summarize(out, study: RigStudy, command: str | None = None) -> dict:
    """Writes ``table.md``, ``rig_study.md`` and ``rig_study.png`` from ``results.csv``, and
    for a tuning study ``tuning.md`` (each method's best candidate, then every candidate);
    returns ``{"table": entries, "verdict": lines}``. ``command``: what the pages say made
    them (default: the ``cartpole rig-study`` of the study's fields)."""
    out = Path(out)
    rows = read_results(out / "results.csv")
    entries = table(rows, study)
    lines = verdict(entries)
    write_metadata(out, {"results.csv": RIG_STUDY})    # the columns' units, CSVW
    write_text(out / "table.md", markdown(entries))
    command = command or (f"cartpole rig-study --methods {','.join(study.methods)} --presets "
               f"{','.join(study.presets)} --variants {study.variants} --seed {study.seed}"
               + (" --edge-rigs" if study.edge_rigs else "")
               + (f" --rate {study.rate:g}" if study.rate is not None else "")
               + (" --clock real" if study.clock == "real" else ""))
    write_text(out / "rig_study.md",
        page_header(command, "DIR/rig_study.md") + "\n# Rig study\n\n"
        + f"{count_text(len(rows), 'run')}: {', '.join(study.methods)} on "
        f"{', '.join(study.presets)}, over {count_text(len(study.variant_points()), 'rig')}: "
        + describe_rigs(study) + ".\n\n" + markdown(entries) + "\n" + "\n".join(lines) + "\n")
    if study.candidates:                 # a tuning study: the winners, no verdict
        best = best_candidates(entries)
        write_text(out / "tuning.md",
            page_header(command, "DIR/tuning.md") + f"\n# Tuning {_tuned(study)} for the "
            f"{' and '.join(study.presets)}: the best candidate of each method\n\n"
            f"{count_text(len(rows), 'run')}: {', '.join(study.methods)} on "
            f"{', '.join(study.presets)}, each candidate over "
            f"{count_text(len(study.variant_points()), 'rig')}: " + describe_rigs(study)
            + ". The best (`cartpole.studies.rig_study.best_candidates`): the most "
            "targets met on the calibrated rig, then the most rigs balanced, then the most "
            "meeting every target, then the smallest median IAE of theta; the figures are "
            "medians over the rigs, the columns those of the rig study's table "
            "(docs/data.md, `rig_study`), the targets `cartpole.studies.rig_study.TARGETS`.\n\n"
            + markdown([e for group in best.values() for e in group])
            + "\n## Every candidate\n\n" + markdown(entries))
    plot(rows, study, out / "rig_study.png")
    return {"table": entries, "verdict": lines}


def _tuned(study: RigStudy) -> str:
    """What a tuning study's candidates set: the gains, or the swing-up's settings."""
    keys = {k for group in study.candidates.values() for c in group for k in c}
    if keys == {"coulomb_compensation"}:
        return "the master's share of the rig's Coulomb friction"
    return "the swing-up's pump settings" if keys == {"swingup"} else "the gains"


def plot(rows: list[dict], study: RigStudy, path: Path) -> Path:
    """Per preset: each method's force RMS above :data:`FORCE_CUTOFF_HZ`, peak-to-peak, RMS
    above its moving average and share at the force limit, one dot per balanced run, each
    target dashed, and its balanced share."""
    shown = ("u_rms_above_2hz_n", "u_peak_to_peak_n", "u_rms_above_ma_n", "at_limit_share")
    with figure(path, 110, len(study.presets), len(shown) + 1,
                figsize=(4 * (len(shown) + 1), 3.2 * len(study.presets)),
                squeeze=False) as (fig, axes):
        for i, preset in enumerate(study.presets):
            for j, key in enumerate(shown):
                ax = axes[i][j]
                for k, m in enumerate(study.methods):
                    ys = [r[key] for r in rows if r["preset"] == preset and r["method"] == m
                          and r["balanced"] and math.isfinite(r[key])]
                    ax.plot([k] * len(ys), ys, "o", alpha=0.5)
                if key in TARGETS:
                    ax.axhline(TARGETS[key], color="k", linestyle="--", linewidth=0.8)
                ax.set_xticks(range(len(study.methods)), study.methods, fontsize=8)
                ax.set_title(f"{preset}: {key}", fontsize=9)
            ax = axes[i][-1]
            shares = [sum(r["balanced"] for r in rows if r["preset"] == preset
                          and r["method"] == m) / max(1, sum(r["preset"] == preset and
                                                             r["method"] == m for r in rows))
                      for m in study.methods]
            ax.bar(range(len(study.methods)), shares)
            ax.set_xticks(range(len(study.methods)), study.methods, fontsize=8)
            ax.set_ylim(0, 1)
            ax.set_title(f"{preset}: balanced share", fontsize=9)
        fig.tight_layout()
    return path
