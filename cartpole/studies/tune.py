"""How the rig presets' gains were found: grids of HIL runs on the sim rig.

    cartpole rig-tune [--workers 2] [--stage 3]

Every point is a ``cartpole hil --rig sim --clock virtual`` run through the very
controller FMU. Stage 1: the balance gains (ASTDTSMC over its preset) on the
catch; a point qualifies when it balances with the cart inside +-0.15 m, the
smallest IAE of the angle wins. Stage 2: with those gains, the swing-up settings
and the handover angle; a point qualifies when the swing-up ends balanced, the
smallest cart excursion wins. Stage 3 (``--stage 3`` runs it alone, over the
current presets): the swing-up's energy overshoot, acceleration cap and handover
window, scored by the number of loop rates in ``RATES`` at which the swing-up
balances (the catch at the handover depends on where the sampling lands), ties
broken by the cart excursion of the runs that balance. Prints every point and the
winners. Stages "gains" and "swingup" (``--stage gains|swingup --out DIR``): every
method's catch or swing-up gains, candidates over rig variants on Dask
(:func:`tune_gains`, :func:`tune_swingup_gains`); stage "pump" the swing-up's pump the
same way (:func:`tune_pump`), stage "coulomb" the master's share of the rig's Coulomb
friction (:func:`tune_coulomb`). Their objective is
:func:`cartpole.studies.rig_study.best_candidates`: every target met on the calibrated rig
(the force's bounds among them: its RMS above 2 Hz, its peak-to-peak), then the most
variants balanced, then the most meeting every target, then the smallest median IAE of
theta.
"""
from __future__ import annotations

import dataclasses
import itertools
import multiprocessing
import tempfile
from pathlib import Path

from cartpole.cosim import paths
from cartpole.hil import presets

__all__ = ["BALANCE_GRID", "SWING_GRID", "HANDOVER_GRID", "RATES", "GAIN_GRIDS", "variant",
           "run_point", "stage3", "tune", "gain_study", "tune_gains", "SWINGUP_GAIN_GRIDS",
           "swingup_gain_study", "tune_swingup_gains", "PUMP_GRID", "pump_study", "tune_pump",
           "COULOMB_GRID", "coulomb_study", "tune_coulomb"]

BALANCE_GRID = {"lambda1": [4.0, 8.0], "lambda2": [1.0, 2.0], "z_U": [0.15, 0.3],
                "phi_z": [0.5, 1.0], "L1": [10.0, 30.0]}
SWING_GRID = {"v_pump": [0.45, 0.5], "k_x": [5.0, 8.0], "k_v": [1.0, 3.0],
              "handover_deg": [25.0, 30.0]}
HANDOVER_GRID = {"overshoot": [0.0, 0.05, 0.1], "a_max": [5.0, 10.0],
                 "handover_deg": [15.0, 25.0], "handover_x": [0.1, 0.15]}
RATES = (200.0, 250.0, 300.0, 400.0, 500.0, 600.0, 800.0, 1000.0, 1250.0)


# Stage "gains": every method's rig gains, each candidate on the catch over rig variants
# (cartpole.studies.rig_study, on Dask). The grids span what the rig tolerates: a boundary
# layer wide enough for quantized encoders, switching or super-twisting gains that keep
# the force off its limit, the slopes that keep the cart inside 0.25 m.
# Inside its boundary layer a law's switching term is the linear gain K/phi1 (ADTSMC's fixed
# one K/phi2). The first grids (K 64-150, phi1 10-40, lambda1 4-8, lambda2 1-1.5, L1 3-8)
# were tuned with the Kalman filter designed for quantization alone. With the filter designed
# for 2 counts of encoder noise (controller.estimators.NOISE_COUNTS) the force is smooth, but
# its lag turns the highest linear gains (K/phi2 = 20) into a limit cycle at the force limit,
# and the cart's Coulomb friction a slow one of the cart (+-0.06 m, the pole +-1 deg) that a
# softer cart surface (lambda2 0.5) damps: this grid is around those measurements. ASTDTSMC's
# integral gain L2 (1 before) takes up the uncompensated friction: with L2 = 1 the cart ran
# into its soft limit on the variants with friction x1.5 to x1.8.
_CURE = {"zdot_cutoff": [1.0]}     # every sliding-mode candidate: zdot through a 1 Hz low pass
# With the force-model Kalman filter (the presets' estimator) every candidate of the first
# grids met every target on every rig, the force above 2 Hz at 0.09-0.14 N of the 0.6 N
# allowed: room to stiffen. So each grid also tries a steeper pole surface (lambda1) and a
# harder switching or super-twisting term (K, L1), and LQR a heavier angle weight, against
# the same objective: the least IAE of theta within the force bounds.
GAIN_GRIDS = {
    "dsmc": {"lambda1": [6.0, 8.0], "lambda2": [0.5, 1.0], "z_U": [0.15], "phi_z": [1.0],
             "K": [150.0, 250.0], "phi1": [10.0], **_CURE},
    "dtsmc": {"lambda1": [4.0, 6.0], "lambda2": [0.5, 1.0], "z_U": [0.15], "phi_z": [1.0],
              "K": [150.0, 250.0], "phi1": [10.0], **_CURE},
    "adtsmc": {"lambda1": [5.0, 7.0], "lambda2": [0.3, 0.5], "z_U": [0.15], "phi_z": [1.0],
               "K": [50.0, 100.0], "phi1": [10.0], "kappa1": [0.05], **_CURE},
    "astdtsmc": {"lambda1": [4.0, 6.0], "lambda2": [0.3, 0.5], "z_U": [0.15], "phi_z": [1.0],
                 "L1": [8.0, 12.0], "L2": [20.0], "phi_st": [0.1, 0.15], **_CURE},
    "lqr": {"q_x": [0.25], "q_theta": [0.1, 0.2, 0.5], "r_u": [1.0, 3.0]},
}
# The catch as long as the targets' (their |theta| bound is over the last 10 s of 30 s). The
# swing-up has a stage of its own (SWINGUP_GAIN_GRIDS).
GAIN_VARIANTS, GAIN_SEED, GAIN_DURATION = 4, 1, 30.0


def gain_study(methods=None, variants: int = GAIN_VARIANTS, seed: int = GAIN_SEED,
               duration: float = GAIN_DURATION):
    """The tuning study of stage "gains": each method's :data:`GAIN_GRIDS` on the catch over
    the calibrated rig and ``variants`` more (another seed than the rig study's 0, so that the
    rig study judges the winners on rigs they were not chosen on)."""
    from cartpole.studies.rig_study import RigStudy

    methods = list(methods or GAIN_GRIDS)
    return RigStudy(methods=methods, presets=["catch"], variants=variants, seed=seed,
                    duration_catch=duration,
                    candidates={m: _grid(GAIN_GRIDS[m]) for m in methods})


def tune_gains(out, workers=None, controller_fmu=paths.CONTROLLER_FMU, methods=None) -> dict:
    """Run :func:`gain_study` into ``out``; prints and returns each method's best entry
    (:func:`cartpole.studies.rig_study.best_candidates`)."""
    return _run_stage(gain_study(methods), "gains", out, workers, controller_fmu, methods)


def _run_stage(study, stage: str, out, workers, controller_fmu, methods=None,
               every: bool = False) -> dict:
    """Run a stage's tuning ``study`` into ``out``; prints each method's best entries (first
    every candidate's, with ``every``) and returns them
    (:func:`cartpole.studies.rig_study.best_candidates`)."""
    from cartpole.studies import rig_study

    result = rig_study.run_rig_study(study, out, workers=workers, controller_fmu=controller_fmu,
                                     command=_command(stage, methods))
    if every:
        print(rig_study.markdown(result["table"]))
    best = rig_study.best_candidates(result["table"])
    print(rig_study.markdown([e for group in best.values() for e in group]))
    return best


# Stage "swingup": every method's swing-up gains (cartpole.hil.presets.SWINGUP_METHOD_GAINS),
# each candidate on the 60 s swing-up of the swing-up preset (its settings, handover window
# and estimator) over the calibrated rig and SWINGUP_VARIANTS more (seed GAIN_SEED, the
# pump's rigs). The grids are around the catch's rig gains: after the handover the law
# catches a pole that comes up with energy to spare, and the cart loop (phi_z) stops the cart
# that catch set moving; a stiffer pole surface (lambda1) holds the angle closer.
_SWING_SMC = {"lambda2": [1.0], "z_U": [0.15], "K": [150.0], "phi1": [10.0], **_CURE}
SWINGUP_GAIN_GRIDS = {
    "dsmc": {**_SWING_SMC, "lambda1": [6.0, 8.0], "phi_z": [1.0, 1.5]},
    "dtsmc": {**_SWING_SMC, "lambda1": [5.5, 6.0], "phi_z": [1.5, 1.75]},
    "adtsmc": {**_SWING_SMC, "K": [100.0], "kappa1": [0.05], "lambda1": [5.0, 7.0],
               "phi_z": [1.5, 2.0]},
    "astdtsmc": {"lambda1": [4.0, 5.0], "lambda2": [0.3], "z_U": [0.15], "phi_z": [1.0, 1.5],
                 "L1": [8.0, 12.0], "L2": [20.0], "phi_st": [0.15], **_CURE},
    "lqr": {"q_x": [0.25], "q_theta": [0.1, 0.2], "r_u": [3.0, 5.0]},
}
SWINGUP_VARIANTS, SWINGUP_DURATION = 32, 60.0


def swingup_gain_study(methods=None, variants: int = SWINGUP_VARIANTS, seed: int = GAIN_SEED,
                       duration: float = SWINGUP_DURATION):
    """The tuning study of stage "swingup": each method's :data:`SWINGUP_GAIN_GRIDS` on the
    swing-up over the calibrated rig and ``variants`` more (seed ``seed``, not the rig
    study's 0)."""
    from cartpole.studies.rig_study import RigStudy

    methods = list(methods or SWINGUP_GAIN_GRIDS)
    return RigStudy(methods=methods, presets=["swingup"], variants=variants, seed=seed,
                    duration_swingup=duration,
                    candidates={m: _grid(SWINGUP_GAIN_GRIDS[m]) for m in methods})


# Stage "pump": the swing-up's pump (cartpole.hil.presets.SWINGUP: the cart speed it asks for,
# its speed loop, the centring's position gain), each candidate with ASTDTSMC and its swing-up
# gains on the 60 s swing-up over the calibrated rig and PUMP_VARIANTS more (seed GAIN_SEED;
# the rig study judges the winner on seed 0's). The pump's speed is bounded by the track (the
# cart reverses each half swing: +-v_pump T/4 about the centre) and the motor's top speed.
# A first round over 16 variants also tried v_pump = 0.5 m/s (65 to 71 % balanced: the cart's
# excursion then reaches the soft limits) and tied 0.40 and 0.45 m/s (k_vel 30, k_x 8) at 16 of
# 17 rigs; 32 variants tell them apart.
PUMP_GRID = {"v_pump": [0.4, 0.45], "k_vel": [20.0, 30.0], "k_x": [5.0, 8.0]}
PUMP_VARIANTS = SWINGUP_VARIANTS      # the same rigs as the swing-up gains'


def pump_study(variants: int = PUMP_VARIANTS, seed: int = GAIN_SEED,
               duration: float = SWINGUP_DURATION):
    """The tuning study of stage "pump": :data:`PUMP_GRID` over the swing-up's settings."""
    from cartpole.studies.rig_study import RigStudy

    return RigStudy(methods=["astdtsmc"], presets=["swingup"], variants=variants, seed=seed,
                    duration_swingup=duration,
                    candidates={"astdtsmc": [{"swingup": c} for c in _grid(PUMP_GRID)]})


def tune_pump(out, workers=None, controller_fmu=paths.CONTROLLER_FMU) -> dict:
    """Run :func:`pump_study` into ``out``; prints and returns the best candidate's entry
    (:func:`cartpole.studies.rig_study.best_candidates`)."""
    return _run_stage(pump_study(), "pump", out, workers, controller_fmu, every=True)


# Stage "coulomb": the master's share of the rig's Coulomb friction
# (cartpole.hil.presets.COULOMB_COMPENSATION), each share with ASTDTSMC and its presets' gains
# on the catch and the swing-up over the calibrated rig and PUMP_VARIANTS more (seed
# GAIN_SEED). One share for every method: it is the master's, not a law's. Too little leaves
# the stick-slip cycle of the cart's friction that the laws' integral terms hunt; more than a
# rig has is a negative friction, which drives a cycle of its own: the grid stops at 0.5, the
# least friction of the rigs the presets are for (the rig study's 0.5 to 2 times).
COULOMB_GRID = (0.0, 0.25, 0.5)


def coulomb_study(variants: int = PUMP_VARIANTS, seed: int = GAIN_SEED) -> "RigStudy":
    """The tuning study of stage "coulomb": :data:`COULOMB_GRID` on both presets."""
    from cartpole.studies.rig_study import RigStudy

    return RigStudy(methods=["astdtsmc"], presets=["catch", "swingup"], variants=variants,
                    seed=seed, duration_swingup=SWINGUP_DURATION,
                    candidates={"astdtsmc": [{"coulomb_compensation": c}
                                             for c in COULOMB_GRID]})


def tune_coulomb(out, workers=None, controller_fmu=paths.CONTROLLER_FMU) -> dict:
    """Run :func:`coulomb_study` into ``out``; prints and returns the best share's entries
    (:func:`cartpole.studies.rig_study.best_candidates`)."""
    return _run_stage(coulomb_study(), "coulomb", out, workers, controller_fmu, every=True)


def tune_swingup_gains(out, workers=None, controller_fmu=paths.CONTROLLER_FMU,
                       methods=None) -> dict:
    """Run :func:`swingup_gain_study` into ``out``; prints and returns each method's best
    entry (:func:`cartpole.studies.rig_study.best_candidates`)."""
    return _run_stage(swingup_gain_study(methods), "swingup", out, workers, controller_fmu,
                      methods)


def _command(stage: str, methods=None) -> str:
    """The command of a stage, as its pages say (the API's ``methods`` has no flag)."""
    return (f"cartpole rig-tune --stage {stage} --out DIR"
            + (f" (methods {', '.join(methods)})" if methods else ""))


def _grid(grid):
    return [dict(zip(grid, values)) for values in itertools.product(*grid.values())]




def variant(name: str, gains: dict, swing: dict | None) -> presets.Preset:
    """Preset ``name`` with ``gains`` over its gains and ``swing`` over its swing-up settings
    (:data:`cartpole.hil.presets.HANDOVER_FIELDS` among them set the handover window); the preset is left as is."""
    base = presets.PRESETS[name]
    changes = {"gains": {**base.gains, **gains}}
    if swing:
        swing = dict(swing)
        for window in presets.HANDOVER_FIELDS:
            changes[window] = swing.pop(window, getattr(base, window))
        changes["swingup"] = {**base.swingup, **swing}
    return dataclasses.replace(base, **changes)


def run_point(name: str, gains: dict, swing: dict | None, controller: str,
              duration: float, rate: float = 1000.0) -> dict:
    """One virtual-clock HIL run of preset ``name`` with gains and swing-up settings over it
    (:func:`variant`)."""
    from cartpole.hil.master import HilConfig, run_hil

    with tempfile.TemporaryDirectory() as tmp:
        return run_hil(HilConfig(rig="sim", controller=controller,
                                 preset=variant(name, gains, swing), clock="virtual",
                                 duration=duration, plots=False, rate=rate,
                                 log=str(Path(tmp) / "log.csv")))


def _catch(args):
    gains, controller = args
    return gains, run_point("catch", gains, None, controller, 8.0)


def _swing(args):
    gains, swing, controller = args
    return swing, run_point("swingup", gains, swing, controller, 15.0)


def _rates(args):
    swing, rate, controller = args
    return swing, rate, run_point("swingup", {}, swing, controller, 15.0, rate)


def stage3(pool, controller) -> tuple:
    """The handover settings balancing at the most loop rates (then the least cart travel)."""
    points = _grid(HANDOVER_GRID)
    score = {i: [0, 0.0] for i in range(len(points))}
    jobs = [(sw, rate, controller) for sw in points for rate in RATES]
    for swing, rate, s in pool.imap(_rates, jobs):
        i = points.index(swing)
        if s["balanced"]:                      # the cart travel of the runs that balance
            score[i][0] += 1
            score[i][1] = max(score[i][1], s["max_abs_x_m"])
        print(f"handover {'OK' if s['balanced'] else '  '} {swing} {rate:g} Hz "
              f"x={s['max_abs_x_m']:.3f} {s['stop_reason']}", flush=True)
    best = max(score, key=lambda i: (score[i][0], -score[i][1]))
    for i, (n, x) in score.items():
        print(f"  {points[i]}: balanced at {n} of {len(RATES)} rates, max |x| {x:.3f} m "
              "over those")
    print(f"handover settings: {points[best]} ({score[best][0]} of {len(RATES)} rates)")
    return points[best], score[best]


def tune(workers: int = 2, controller_fmu: str = paths.CONTROLLER_FMU,
         stage: int | None = None) -> int:
    """Stages 1 to 3 (only 3 with ``stage=3``) on ``workers`` processes, printing as they go.

    ``cartpole rig-tune`` runs it; returns the exit status (1: no balance gains qualify).
    """
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        if stage == 3:
            stage3(pool, controller_fmu)
            return 0
        best = None
        for gains, s in pool.imap(_catch, [(g, controller_fmu) for g in _grid(BALANCE_GRID)]):
            ok = s["balanced"] and s["max_abs_x_m"] < 0.15
            print(f"catch   {'OK' if ok else '  '} {gains} iae={s['iae_theta_deg_s']:.2f} "
                  f"x={s['max_abs_x_m']:.3f} {s['stop_reason']}", flush=True)
            if ok and (best is None or s["iae_theta_deg_s"] < best[1]):
                best = (gains, s["iae_theta_deg_s"])
        if best is None:
            print("no balance gains qualify")
            return 1
        gains = best[0]
        print(f"balance gains: {gains} (IAE {best[1]:.2f} deg s)")
        winner = None
        jobs = [(gains, sw, controller_fmu) for sw in _grid(SWING_GRID)]
        for swing, s in pool.imap(_swing, jobs):
            ok = s["balanced"]
            print(f"swingup {'OK' if ok else '  '} {swing} x={s['max_abs_x_m']:.3f} "
                  f"balanced_s={s['balanced_s']:.2f} {s['stop_reason']}", flush=True)
            if ok and (winner is None or s["max_abs_x_m"] < winner[1]):
                winner = (swing, s["max_abs_x_m"])
        print(f"swing-up settings: {winner}")
        stage3(pool, controller_fmu)
    return 0
