"""How the rig presets' gains were found: grids of HIL runs on the sim rig.

    python -m cartpole.hil.tune [--workers 2]

Every point is a ``cartpole hil --rig sim --clock virtual`` run through the very
controller FMU. Stage 1: the balance gains (ASTDTSMC over its preset) on the
catch; a point qualifies when it balances with the cart inside +-0.15 m, the
smallest IAE of the angle wins. Stage 2: with those gains, the swing-up settings
and the handover angle; a point qualifies when the swing-up ends balanced, the
smallest cart excursion wins. Prints every point and the winners.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import multiprocessing
import tempfile
from pathlib import Path

from . import presets

BALANCE_GRID = {"lambda1": [4.0, 8.0], "lambda2": [1.0, 2.0], "z_U": [0.15, 0.3],
                "phi_z": [0.5, 1.0], "L1": [10.0, 30.0]}
SWING_GRID = {"k_energy": [3.0, 4.5], "k_x": [3.0, 8.0], "k_v": [1.0, 3.0],
              "handover_deg": [25.0, 30.0]}


def _grid(grid):
    return [dict(zip(grid, values)) for values in itertools.product(*grid.values())]


def run_point(name: str, gains: dict, swing: dict | None, controller: str,
              duration: float) -> dict:
    """One virtual-clock HIL run of preset ``name`` with gains and swing-up settings over it."""
    from .master import HilConfig, run_hil

    base = presets.PRESETS[name]
    changes = {"gains": {**base.gains, **gains}}
    if swing:
        swing = dict(swing)
        changes["handover_deg"] = swing.pop("handover_deg", base.handover_deg)
        changes["swingup"] = {**base.swingup, **swing}
    presets.PRESETS[name] = dataclasses.replace(base, **changes)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            return run_hil(HilConfig(rig="sim", controller=controller, preset=name,
                                     clock="virtual", duration=duration, plots=False,
                                     log=str(Path(tmp) / "log.csv")))
    finally:
        presets.PRESETS[name] = base


def _catch(args):
    gains, controller = args
    return gains, run_point("catch", gains, None, controller, 8.0)


def _swing(args):
    gains, swing, controller = args
    return swing, run_point("swingup", gains, swing, controller, 15.0)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--controller", default="dist/CartPoleController.fmu")
    args = parser.parse_args(argv)
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        best = None
        for gains, s in pool.imap(_catch, [(g, args.controller) for g in _grid(BALANCE_GRID)]):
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
        jobs = [(gains, sw, args.controller) for sw in _grid(SWING_GRID)]
        for swing, s in pool.imap(_swing, jobs):
            ok = s["balanced"]
            print(f"swingup {'OK' if ok else '  '} {swing} x={s['max_abs_x_m']:.3f} "
                  f"balanced_s={s['balanced_s']:.2f} {s['stop_reason']}", flush=True)
            if ok and (winner is None or s["max_abs_x_m"] < winner[1]):
                winner = (swing, s["max_abs_x_m"])
        print(f"swing-up settings: {winner}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
