"""Cost per 1 ms communication step: in-process loop against the FMU co-simulation.

Both rows run the same controller and plant code on the same case, interleaved
in one process, so the ratio is measured side by side. Medians of repeats.
"""
from __future__ import annotations

import json
import platform
import statistics
import time

from .case import Case
from .inprocess import simulate_inprocess
from .master import cosimulate


def measure(stop_time=2.0, repeat=5, controller_fmu="dist/CartPoleController.fmu",
            plant_fmu="dist/CartPolePlant.fmu") -> dict:
    case = Case("astdtsmc", "nominal", stop_time=stop_time)
    runs = {"inprocess": [], "fmpy": []}
    for _ in range(repeat):
        for name, run in (("inprocess", lambda: simulate_inprocess(case)),
                          ("fmpy", lambda: cosimulate(case, controller_fmu, plant_fmu))):
            t0 = time.perf_counter()
            run()
            runs[name].append((time.perf_counter() - t0) / case.n_steps * 1e6)
    us = {k: statistics.median(v) for k, v in runs.items()}
    return {"us_per_step": us, "ratios": {"fmpy_over_inprocess": us["fmpy"] / us["inprocess"]},
            "steps_per_run": case.n_steps, "repeat": repeat,
            "machine": f"{platform.processor() or platform.machine()}, "
                       f"Python {platform.python_version()}"}


def main(args) -> int:
    fig = measure(args.stop_time, args.repeat, args.controller_fmu, args.plant_fmu)
    print(f"case: ASTDTSMC, nominal, {fig['steps_per_run']} steps of 1 ms, median of "
          f"{fig['repeat']} runs (FMU rows include instantiation and extraction)")
    for name, us in fig["us_per_step"].items():
        print(f"  {name:10s} {us:8.1f} us/step")
    print(f"  fmpy / inprocess = {fig['ratios']['fmpy_over_inprocess']:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(fig, f, indent=2)
    return 0
