"""Cost per 1 ms communication step of the same closed loop in four engines.

Rows (all measured in one run, interleaved, medians of ``repeat`` runs):

- ``inprocess`` (a): the controller and plant library objects in one Python loop, no FMI;
- ``fmpy`` (b): our master (:func:`cartpole.cosim.master.cosimulate`) on the two FMUs as
  ``cartpole simulate`` and ``reproduce`` run it (one ``cartpole_doStepIO`` per FMU and step
  when the binaries export it: ``fmpy_path`` says which path ran), the whole run (checking,
  instantiating, initializing, stepping, freeing both FMUs), a later run in the process: the
  master checks and extracts each FMU file once per process, so a later run reuses that
  (the row b/a uses); ``fmpy_standard``: the same with the three standard calls per FMU and
  step (``batched=False``); ``fmpy_first``: the first run in a fresh process, which checks
  and extracts both files and loads the slaves' modules (median of ``repeat`` processes,
  one run each, after the interleaved pass); ``fmpy_stepping`` and
  ``fmpy_standard_stepping``: the stepping inside the runs of ``fmpy`` and
  ``fmpy_standard``; ``setup_ms``: the medians of whole less stepping, run by run;
- ``ssp`` (c): FMPy's ``simulate_ssp`` on ``CartPole.ssp`` beside the controller FMU, the
  whole run;
- ``libcosim`` (d): libcosim's fixed-step algorithm on the two FMUs, the whole run;
- ``controller_fmu`` and ``plant_fmu``: one FMU alone (set inputs, step, get outputs).

The rows are wall time; b/a and the standard calls' b/a are also given on this process's CPU
time (``cpu_ratios``), which the load of other processes on a shared machine inflates less.

Plus the ratios b/a (and the standard calls' b/a beside it), c/b, d/b, the wall time of 10 s
of the nominal ASTDTSMC case through the FMUs, the peak RSS of a 600 s streamed
co-simulation (in a fresh process), and where a step through the FMUs goes, on each path
(:func:`step_share`): how much of it runs in the slaves' Python (their ``do_step``) and how
much in the FMI layer (ctypes, the shim and its call into Python).
"""
from __future__ import annotations

import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from ctypes import c_double
from functools import partial
from pathlib import Path

from cartpole.cosim import paths
from cartpole.cosim.case import Case
from cartpole.cosim.inprocess import simulate_inprocess
from cartpole.cosim.master import (CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, PLANT_INPUTS,
                                   PLANT_OUTPUTS, CoSimulation, FmuInstance, cosimulate)

PATHS = ("batched", "standard")    # one cartpole_doStepIO per FMU and step, or three calls

__all__ = ["PATHS", "measure", "step_share", "timed_cosimulation", "first_run_s", "peak_rss_mb",
           "plants", "study_throughput", "plants_markdown", "main", "LABELS", "page"]

_RSS_SCRIPT = """
import resource, sys
from cartpole.cosim import paths
from cartpole.cosim.case import Case
from cartpole.cosim.master import CoSimulation, STREAM_BUFFER_STEPS
case = Case("astdtsmc", "nominal", stop_time=float(sys.argv[3]))
with CoSimulation(case, sys.argv[1], sys.argv[2], buffer_steps=STREAM_BUFFER_STEPS) as sim:
    sim.stream(sys.argv[4])
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
"""


def peak_rss_mb(stop_time: float, controller_fmu, plant_fmu) -> float:
    """Peak resident memory [MB] of a fresh process streaming ``stop_time`` s to a CSV."""
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", _RSS_SCRIPT, str(controller_fmu),
                              str(plant_fmu), str(stop_time), str(Path(tmp) / "run.csv")],
                             capture_output=True, text=True, check=True)
    return float(out.stdout.split()[-1])


def _alone(path, label, inputs, outputs, values, n, step) -> float:
    """Seconds for ``n`` steps of one FMU with fixed inputs."""
    inst = FmuInstance(path, label, inputs, outputs, logging_on=False)
    try:
        inst.initialize(values, 0.0, n * step)
        for i, v in enumerate((0.05, 0.0, 0.0, 0.0)[:inst.n_in]):
            inst.in_values[i] = v
        one_step = inst.step
        t0 = time.perf_counter()
        for k in range(n):
            one_step(k * step, step)
        return time.perf_counter() - t0
    finally:
        inst.close()


def _slave_class(inst: FmuInstance):
    """The slave class this instance runs: the bundled package whose GUID is the FMU's."""
    name = inst.md.coSimulation.modelIdentifier
    for module, loaded in list(sys.modules.items()):
        package = sys.modules.get(module.rpartition(".")[0])
        if module.endswith("_lib.slave") and getattr(package, "GUID", None) == inst.md.guid:
            return getattr(loaded, name)
    raise RuntimeError(f"{inst.path.name}: its slave is not loaded in this process")


def step_share(path, label, inputs, outputs, values, n, step, batched=False) -> dict:
    """Time each FMI call of ``n`` steps of one FMU alone, and the slave's ``do_step`` inside.

    The slave class's ``do_step`` is wrapped by a timer for this pass only, so the time
    in Python is measured, not estimated; the FMI layer is the rest of the calls' time.

    Parameters
    ----------
    path : str or Path
        The FMU.
    label : str
        ``'controller'`` or ``'plant'``, for messages.
    inputs, outputs : sequence of str
        The Real signals set and read every step.
    values : dict
        The parameters to initialize with.
    n : int
        Steps of ``step`` seconds each, on fixed inputs.
    step : float
    batched : bool
        Time the one ``cartpole_doStepIO`` call per step instead of the three standard
        calls (the FMU must export it).

    Returns
    -------
    dict
        Microseconds per step: ``set``, ``do_step``, ``get`` (the standard calls as the host
        sees them) or ``step_io`` (batched), ``python`` (inside the slave's ``do_step``) and
        ``fmi`` (the calls less ``python``).
    """
    inst = FmuInstance(path, label, inputs, outputs, logging_on=False, batched=batched)
    try:
        if inst.batched != batched:
            raise RuntimeError(f"{label} FMU {path}: its binary does not export "
                               "cartpole_doStepIO")
        inst.initialize(values, 0.0, n * step)
        for i, v in enumerate((0.05, 0.0, 0.0, 0.0)[:inst.n_in]):
            inst.in_values[i] = v
        with _timing_do_step(inst) as inside:
            spent = (_time_step_io if batched else _time_standard_calls)(inst, label, n, step)
    finally:
        inst.close()
    keys = ("step_io",) if batched else ("set", "do_step", "get")
    us = {key: v / n * 1e6 for key, v in zip(keys, spent)}
    us["python"] = inside[0] / n * 1e6
    us["fmi"] = sum(us[key] for key in keys) - us["python"]
    return us


@contextlib.contextmanager
def _timing_do_step(inst: FmuInstance):
    """The slave class's ``do_step`` wrapped by a timer while the block runs; yields
    ``[seconds spent inside it]``."""
    cls = _slave_class(inst)
    original = cls.__dict__["do_step"]
    inside = [0.0]
    clock = time.perf_counter

    def timed(self, current_time, step_size):      # the guard's own signature
        t0 = clock()
        try:
            return original(self, current_time, step_size)
        finally:
            inside[0] += clock() - t0
    cls.do_step = timed
    try:
        yield inside
    finally:
        cls.do_step = original


def _time_step_io(inst: FmuInstance, label: str, n: int, step: float) -> list:
    """``[seconds]`` of ``n`` ``cartpole_doStepIO`` calls, each timed."""
    c, n_in, n_out = inst._args
    step_io = inst._step_io
    in_vr, in_values, out_vr, out_values = inst.in_vr, inst.in_values, inst.out_vr, \
        inst.out_values
    clock = time.perf_counter
    h = c_double(step)
    spent = [0.0]
    for k in range(n):
        t0 = clock()
        s1 = step_io(c, in_vr, n_in, in_values, c_double(k * step), h, 1, out_vr, n_out,
                     out_values)
        spent[0] += clock() - t0
        if s1 > 1:
            raise RuntimeError(f"{label} FMU: a call failed at step {k}")
    return spent


def _time_standard_calls(inst: FmuInstance, label: str, n: int, step: float) -> list:
    """``[seconds]`` of fmi2SetReal, fmi2DoStep and fmi2GetReal over ``n`` steps, each call
    timed."""
    c, n_in, n_out = inst._args
    set_in, do_step, get_out = inst._set_in, inst._do_step, inst._get_out
    in_vr, in_values, out_vr, out_values = inst.in_vr, inst.in_values, inst.out_vr, \
        inst.out_values
    clock = time.perf_counter
    h = c_double(step)
    spent = [0.0, 0.0, 0.0]
    for k in range(n):
        t0 = clock()
        s1 = set_in(c, in_vr, n_in, in_values)
        t1 = clock()
        s2 = do_step(c, c_double(k * step), h, 1)
        t2 = clock()
        s3 = get_out(c, out_vr, n_out, out_values)
        t3 = clock()
        spent[0] += t1 - t0
        spent[1] += t2 - t1
        spent[2] += t3 - t2
        if max(s1, s2, s3) > 1:
            raise RuntimeError(f"{label} FMU: a call failed at step {k}")
    return spent


_FIRST_RUN_SCRIPT = """
import sys
from cartpole.cosim.case import Case
from cartpole.studies.bench import timed_cosimulation
case = Case("astdtsmc", "nominal", stop_time=float(sys.argv[3]))
print(*timed_cosimulation(case, sys.argv[1], sys.argv[2]))
"""


def timed_cosimulation(case, controller_fmu, plant_fmu, batched=True
                       ) -> tuple[float, float, float, float]:
    """:func:`cosimulate` timed: the whole call and, inside it, the stepping [s].

    Parameters
    ----------
    case : Case
    controller_fmu, plant_fmu : str or Path
    batched : bool
        :class:`CoSimulation`'s ``batched`` (default, as :func:`cosimulate`).

    Returns
    -------
    whole, stepping, cpu_whole, cpu_stepping : float
        Seconds of the whole run (checking, instantiating, initializing, stepping,
        reading the result, freeing both FMUs) and of its stepping alone, on the wall
        clock and in this process's CPU time: the set-up of a run is their difference,
        measured on the same run.
    """
    w0, c0 = time.perf_counter(), time.process_time()
    with CoSimulation(case, controller_fmu, plant_fmu, batched=batched) as sim:  # cosimulate's
        w1, c1 = time.perf_counter(), time.process_time()
        sim.run()
        w2, c2 = time.perf_counter(), time.process_time()
        sim.result()
    w3, c3 = time.perf_counter(), time.process_time()
    return w3 - w0, w2 - w1, c3 - c0, c2 - c1


def first_run_s(stop_time: float, controller_fmu, plant_fmu) -> tuple[float, float]:
    """:func:`timed_cosimulation` of the first run in a fresh process.

    Parameters
    ----------
    stop_time : float
        Horizon of the nominal ASTDTSMC run [s].
    controller_fmu, plant_fmu : str or Path

    Returns
    -------
    whole, stepping : float
        Seconds; the whole run includes checking and extracting both FMU files and
        loading the slaves' modules (not the imports of the master itself).
    """
    out = subprocess.run([sys.executable, "-c", _FIRST_RUN_SCRIPT, str(controller_fmu),
                          str(plant_fmu), str(stop_time)],
                         capture_output=True, text=True, check=True)
    whole, stepping = map(float, out.stdout.split()[-4:-2])
    return whole, stepping


def measure(stop_time=10.0, repeat=7, controller_fmu=paths.CONTROLLER_FMU,
            plant_fmu=paths.PLANT_FMU, ssp=None, rss_stop_time=600.0) -> dict:
    """All the figures as a dict (see the module docstring)."""
    ssp = Path(ssp) if ssp else paths.beside(controller_fmu, "ssp")
    case = Case("astdtsmc", "nominal", stop_time=stop_time)
    n = case.n_steps
    # Every in-process run of row b is a later run: this one checks and extracts the FMUs,
    # and says which path cosimulate takes on these files.
    with CoSimulation(case, controller_fmu, plant_fmu) as sim:
        path = "batched" if sim.batched else "standard"
        sim.run()
    rows = _rows(case, controller_fmu, plant_fmu, ssp)
    shares = _shares(case, controller_fmu, plant_fmu, PATHS if path == "batched"
                     else ("standard",))
    seconds = {name: [] for name in rows}
    measured = {key: [] for key in shares}
    for _ in range(repeat):
        for name, run in rows.items():
            seconds[name].append(run())
        for key, run in shares.items():
            measured[key].append(run())
    # The fresh processes run after the interleaved pass: an in-process run right after one
    # was measured 20-30 % slower here (the parent waited while the other loads took its core).
    seconds["fmpy_first"] = [first_run_s(stop_time, controller_fmu, plant_fmu)
                             for _ in range(repeat)]
    setup_ms = {key: statistics.median(r[0] - r[1] for r in seconds[name]) * 1e3
                for key, name in (("later", "fmpy"), ("first", "fmpy_first"),
                                  ("standard", "fmpy_standard"))}
    wall, cpu = _wall_and_cpu(seconds)
    us = {name: statistics.median(wall[name]) / n * 1e6 for name in LABELS}
    cpu_us = {name: statistics.median(runs) / n * 1e6 for name, runs in cpu.items()}
    return {
        "us_per_step": us,
        "ratios": _ratios(us),
        "cpu_us_per_step": cpu_us,
        "cpu_ratios": {"b_over_a": cpu_us["fmpy"] / cpu_us["inprocess"],
                       "b_standard_over_a": cpu_us["fmpy_standard"] / cpu_us["inprocess"],
                       "b_stepping_over_a": cpu_us["fmpy_stepping"] / cpu_us["inprocess"],
                       "b_standard_stepping_over_a":
                           cpu_us["fmpy_standard_stepping"] / cpu_us["inprocess"]},
        "b_over_a_uses": "fmpy",
        "fmpy_path": path,
        "setup_ms": setup_ms,
        "wall_s_10s_astdtsmc": statistics.median(wall["fmpy"]) * 10.0 / stop_time,
        "step_share_us": _share_medians(measured),
        "peak_rss_mb_600s": peak_rss_mb(rss_stop_time, controller_fmu, plant_fmu),
        "rss_stop_time_s": rss_stop_time,
        "case": f"ASTDTSMC, nominal, {stop_time:g} s, {n} steps of 1 ms",
        "repeat": repeat,
        "machine": f"{platform.processor() or platform.machine()}, "
                   f"Python {platform.python_version()}, {platform.system()}",
    }


def _timed(run):
    """``run`` timed, set-up included: a function returning (wall, CPU) seconds."""
    def seconds():
        w0, c0 = time.perf_counter(), time.process_time()
        run()
        return time.perf_counter() - w0, time.process_time() - c0
    return seconds


def _rows(case, controller_fmu, plant_fmu, ssp) -> dict:
    """The rows' runs, by name: each called once a round."""
    from cartpole.cosim.engines import run_libcosim, run_simulate_ssp

    n = case.n_steps
    ctrl_values, plant_values = case.controller_values(), case.plant_values()
    return {
        "inprocess": _timed(lambda: simulate_inprocess(case)),
        "fmpy": lambda: timed_cosimulation(case, controller_fmu, plant_fmu),
        "fmpy_standard": lambda: timed_cosimulation(case, controller_fmu, plant_fmu,
                                                    batched=False),
        "ssp": _timed(lambda: run_simulate_ssp(case, ssp)),
        "libcosim": _timed(lambda: run_libcosim(case, controller_fmu, plant_fmu)),
        "controller_fmu": lambda: _alone(controller_fmu, "controller", CONTROLLER_INPUTS,
                                         CONTROLLER_OUTPUTS, ctrl_values, n, case.step),
        "plant_fmu": lambda: _alone(plant_fmu, "plant", PLANT_INPUTS, PLANT_OUTPUTS,
                                    plant_values, n, case.step),
    }


def _shares(case, controller_fmu, plant_fmu, ways) -> dict:
    """The :func:`step_share` runs, by ``(way, FMU)``."""
    ctrl_values, plant_values = case.controller_values(), case.plant_values()
    n = case.n_steps
    shares = {}
    for way in ways:
        batched = way == "batched"
        shares[way, "controller"] = partial(step_share, controller_fmu, "controller",
                                            CONTROLLER_INPUTS, CONTROLLER_OUTPUTS, ctrl_values,
                                            n, case.step, batched)
        shares[way, "plant"] = partial(step_share, plant_fmu, "plant", PLANT_INPUTS,
                                       PLANT_OUTPUTS, plant_values, n, case.step, batched)
    return shares


def _wall_and_cpu(seconds: dict) -> tuple[dict, dict]:
    """The runs' wall and CPU seconds by row, the stepping rows split out.

    CPU time of the rows b/a compares (one thread in this process): the master's runs give
    (whole, stepping, cpu_whole, cpu_stepping), _timed (wall, cpu), _alone its wall time.
    """
    cpu = {"inprocess": [r[1] for r in seconds["inprocess"]]}
    wall = {name: [r[0] if isinstance(r, tuple) else r for r in runs]
            for name, runs in seconds.items()}
    for name in ("fmpy", "fmpy_standard"):
        cpu[name] = [r[2] for r in seconds[name]]
        cpu[f"{name}_stepping"] = [r[3] for r in seconds[name]]
        wall[f"{name}_stepping"] = [r[1] for r in seconds[name]]
    return wall, cpu


def _ratios(us: dict) -> dict:
    a = us["inprocess"]
    return {"b_over_a": us["fmpy"] / a,
            "b_standard_over_a": us["fmpy_standard"] / a,
            "c_over_b": us["ssp"] / us["fmpy"],
            "d_over_b": us["libcosim"] / us["fmpy"],
            "b_stepping_over_a": us["fmpy_stepping"] / a,
            "b_standard_stepping_over_a": us["fmpy_standard_stepping"] / a,
            "b_first_over_a": us["fmpy_first"] / a}


def _share_medians(measured: dict) -> dict:
    """The medians of the :func:`step_share` runs by path and FMU, and both FMUs' sum."""
    share = {way: {} for way, _ in measured}
    for (way, name), runs in measured.items():
        share[way][name] = {key: statistics.median(m[key] for m in runs) for key in runs[0]}
    for parts in share.values():
        python = sum(s["python"] for s in parts.values())
        fmi = sum(s["fmi"] for s in parts.values())
        parts["closed_loop"] = {"python": python, "fmi": fmi,
                                "python_fraction": python / (python + fmi),
                                "fmi_fraction": fmi / (python + fmi)}
    return share


LABELS = {
    "inprocess": "(a) in-process loop, no FMI",
    "fmpy": "(b) our fmpy master, 2 FMUs, whole run",
    "fmpy_stepping": "    (b) stepping only",
    "fmpy_first": "    (b) first run in a fresh process",
    "fmpy_standard": "    (b) standard calls, whole run",
    "fmpy_standard_stepping": "    (b) standard calls, stepping only",
    "ssp": "(c) FMPy simulate_ssp, whole run",
    "libcosim": "(d) libcosim, whole run",
    "controller_fmu": "    controller FMU alone",
    "plant_fmu": "    plant FMU alone",
}


def _print_share(way: str, parts: dict) -> None:
    print(f"  where a step through the FMUs goes, {way} "
          f"({'one cartpole_doStepIO' if way == 'batched' else 'three calls'} per FMU; each "
          "FMU alone, every call timed, the slave's do_step timed inside; medians):")
    for name in ("controller", "plant"):
        s = parts[name]
        calls = (f"cartpole_doStepIO {s['step_io']:.2f} us" if way == "batched" else
                 f"fmi2SetReal {s['set']:.2f} + fmi2DoStep {s['do_step']:.2f} + "
                 f"fmi2GetReal {s['get']:.2f} us")
        print(f"    {name:10s} {calls}: {s['python']:.2f} us in Python (do_step), "
              f"{s['fmi']:.2f} us in the FMI layer")
    loop = parts["closed_loop"]
    print(f"    both: {loop['python']:.2f} us in Python ({loop['python_fraction']:.0%}), "
          f"{loop['fmi']:.2f} us in the FMI layer ({loop['fmi_fraction']:.0%}: ctypes, the shim "
          "and its call into Python)")


def study_throughput(controller_fmu, plant_fmus: dict, runs: int = 20, horizon: float = 10.0,
                     workers: int = 2, repeats: int = 2) -> dict:
    """A study's throughput [runs/s] on a warm LocalCluster of ``workers``, per plant FMU.

    One cluster for all: each plant's FMU files travel in a worker plugin of their own, the
    plants' passes alternate ``repeats`` times (the machine's speed drifts; alternating keeps
    the ratio fair), each pass after every worker has loaded that pair of FMUs.

    Parameters
    ----------
    controller_fmu : str or Path
    plant_fmus : dict
        ``{label: plant FMU path}``.
    runs, horizon, workers, repeats : int, float, int, int
        The study (ASTDTSMC, initial angles from -60 to 60 deg), the cluster, the passes.

    Returns
    -------
    dict
        ``{label: median runs/s}``.
    """
    from dataclasses import asdict

    from dask.distributed import Client

    from cartpole.studies import sweep

    study = sweep.Study(methods=["astdtsmc"], ranges={"theta0_deg": [-60.0, 60.0]},
                        samples=runs, seed=0, horizon=horizon)
    sd, todo = asdict(study), study.runs()
    ctrl = Path(controller_fmu).read_bytes()
    plugins = {label: sweep._new_plugin(dict(zip(sweep.FMU_FILES, (ctrl, Path(p).read_bytes()))))
               for label, p in plant_fmus.items()}
    passes = {label: [] for label in plant_fmus}
    with sweep.local_cluster(workers) as cluster, Client(cluster) as client:
        for plugin in plugins.values():
            client.register_plugin(plugin)
        for _ in range(repeats):
            for label, plugin in plugins.items():
                submit = partial(client.submit, sweep._run_on_worker, study_dict=sd,
                                 plugin=plugin.name, pure=False)
                client.gather([submit(r) for r in todo[:workers]])    # the workers load them
                t = time.perf_counter()
                rows = client.gather([submit(r) for r in todo])
                passes[label].append(len(todo) / (time.perf_counter() - t))
                failed = [r for r in rows if not r.get("ok")]
                if failed:
                    raise RuntimeError(f"{label} plant: {len(failed)} runs failed: "
                                       f"{failed[0]['reason']}")
    return {label: statistics.median(v) for label, v in passes.items()}


def plants(stop_time=10.0, repeat=7, controller_fmu=paths.CONTROLLER_FMU,
           plant_fmu=paths.PLANT_FMU, native_fmu=paths.NATIVE_PLANT_FMU, study_runs=20,
           workers=2, study_repeats=2) -> dict:
    """The Python plant FMU and the native (C) plant FMU side by side, in one run.

    Interleaved, medians of ``repeat``: our master's whole run and its stepping (nominal
    ASTDTSMC, the same controller FMU) and each plant FMU alone, per 1 ms step; the wall
    time of 10 s of that case; then a study's throughput on ``workers`` workers
    (:func:`study_throughput`). The two closed loops' results are checked equal bit for bit
    first: the figures compare the same computation.
    """
    import numpy as np

    from cartpole.studies import sweep

    case = Case("astdtsmc", "nominal", stop_time=stop_time)
    sweep.Study(methods=["astdtsmc"], horizon=stop_time)      # refused now, not after minutes
    n = case.n_steps
    fmus = {"python": plant_fmu, "native": native_fmu}
    results = {label: cosimulate(case, controller_fmu, p) for label, p in fmus.items()}
    same = bool(np.array_equal(results["python"], results["native"]))
    if not same:
        raise RuntimeError("the native plant's closed loop differs from the Python plant's: "
                           "the figures would not compare the same computation")
    whole = {label: [] for label in fmus}
    stepping = {label: [] for label in fmus}
    cpu = {label: [] for label in fmus}
    alone = {label: [] for label in fmus}
    for _ in range(repeat):
        for label, p in fmus.items():
            w, s_, c, _ = timed_cosimulation(case, controller_fmu, p)
            whole[label].append(w)
            stepping[label].append(s_)
            cpu[label].append(c)
            alone[label].append(_alone(p, "plant", PLANT_INPUTS, PLANT_OUTPUTS,
                                       case.plant_values(), n, case.step))
    med = statistics.median
    fig = {label: {"us_per_step": med(whole[label]) / n * 1e6,
                   "cpu_us_per_step": med(cpu[label]) / n * 1e6,
                   "stepping_us_per_step": med(stepping[label]) / n * 1e6,
                   "plant_alone_us_per_step": med(alone[label]) / n * 1e6,
                   "wall_s_10s_astdtsmc": med(whole[label]) * 10.0 / stop_time}
           for label in fmus}
    throughput = study_throughput(controller_fmu, fmus, study_runs, stop_time, workers,
                                  study_repeats)
    for label in fmus:
        fig[label]["study_runs_per_s"] = throughput[label]
    return {"plants": fig,
            "speedup": {key: fig["python"][key] / fig["native"][key]
                        for key in ("us_per_step", "cpu_us_per_step", "stepping_us_per_step",
                                    "plant_alone_us_per_step", "wall_s_10s_astdtsmc")}
            | {"study_runs_per_s": throughput["native"] / throughput["python"]},
            "bit_for_bit": same, "case": f"ASTDTSMC, nominal, {stop_time:g} s, {n} steps of "
            f"1 ms", "repeat": repeat, "study": f"{study_runs} runs of {stop_time:g} s, "
            f"ASTDTSMC, theta0 from -60 to 60 deg, LocalCluster({workers}) warm, median of "
            f"{study_repeats} alternating passes",
            "machine": f"{platform.processor() or platform.machine()}, Python "
                       f"{platform.python_version()}, {platform.system()}, "
                       f"{os.cpu_count()} cores",
            "load_average": os.getloadavg()}


PLANT_ROWS = (("us_per_step", "co-simulation step through both FMUs, whole run", "us"),
              ("cpu_us_per_step", "    the same on this process's CPU time", "us"),
              ("stepping_us_per_step", "    stepping only", "us"),
              ("plant_alone_us_per_step", "plant FMU alone, a step", "us"),
              ("wall_s_10s_astdtsmc", "10 s ASTDTSMC run, wall", "s"),
              ("study_runs_per_s", "study throughput, 2 workers", "runs/s"))


def plants_markdown(fig: dict) -> str:
    """The side-by-side figures of :func:`plants` as a Markdown page (the docs' results)."""
    workers = fig["study"].split("LocalCluster(")[1].split(")")[0]
    lines = ["# Bench: the Python plant FMU and the native plant FMU", "",
             "Generated by `cartpole bench --plants-only --page FILE`; the figures of one run, "
             "side by side.", "",
             f"Case: {fig['case']}; medians of {fig['repeat']} interleaved runs. Study: "
             f"{fig['study']}. Machine: {fig['machine']}, load average "
             + ", ".join(f"{x:.1f}" for x in fig["load_average"])
             + " when it ended (a shared machine: other processes' load inflates every figure).",
             "", "| figure | Python plant (pythonfmu) | native plant (C) | ratio |",
             "|---|---|---|---|"]
    for key, label, unit in PLANT_ROWS:
        label = label.replace("2 workers", f"{workers} workers").strip()
        py, nat = fig["plants"]["python"][key], fig["plants"]["native"][key]
        fmt = ".3f" if unit == "s" else ".2f"
        lines.append(f"| {label} | {py:{fmt}} {unit} | {nat:{fmt}} {unit} | "
                     f"{fig['speedup'][key]:.2f}x |")
    lines += ["", f"Both closed loops give the same result bit for bit: "
              f"{'yes' if fig['bit_for_bit'] else 'no'}.", ""]
    return "\n".join(lines)


def _print_plants(fig: dict) -> None:
    print(f"plants side by side: {fig['case']}, medians of {fig['repeat']}; study: "
          f"{fig['study']}; closed loops equal bit for bit: {fig['bit_for_bit']}")
    for key, label, unit in PLANT_ROWS:
        py, nat = fig["plants"]["python"][key], fig["plants"]["native"][key]
        print(f"  {label:48s} python {py:9.3f} {unit:6s} native {nat:9.3f} {unit:6s} "
              f"({fig['speedup'][key]:.2f}x)")


def main(args) -> int:
    from cartpole.results.outputs import write_text

    native = getattr(args, "native_plant_fmu", None)
    plant_fig = None
    if native:
        plant_fig = plants(args.stop_time, args.repeat, args.controller_fmu, args.plant_fmu,
                           native, study_runs=args.study_runs, workers=args.workers)
        _print_plants(plant_fig)
    if getattr(args, "plants_only", False):
        if args.json:
            write_text(args.json, json.dumps({"plants": plant_fig}, indent=2), "--json")
        if args.page:
            from cartpole.results.outputs import page_header

            command = (f"cartpole bench --plants-only --stop-time {args.stop_time:g} "
                       f"--repeat {args.repeat} --study-runs {args.study_runs} "
                       f"--workers {args.workers}")
            write_text(args.page, page_header(command, args.page) + "\n"
                       + plants_markdown(plant_fig), "--page")
        return 0
    fig = measure(args.stop_time, args.repeat, args.controller_fmu, args.plant_fmu,
                  rss_stop_time=args.rss_stop_time)
    print(f"case: {fig['case']}; median of {fig['repeat']} interleaved runs; {fig['machine']}")
    for name in LABELS:
        print(f"  {LABELS[name]:42s} {fig['us_per_step'][name]:8.2f} us/step")
    r = fig["ratios"]
    path = fig["fmpy_path"]
    print(f"  b/a = {r['b_over_a']:.2f} (stepping only {r['b_stepping_over_a']:.2f}; b is what "
          f"cartpole simulate and reproduce run: here the {path} path, "
          f"{'one cartpole_doStepIO' if path == 'batched' else 'three standard calls'} per FMU "
          f"and step), c/b = {r['c_over_b']:.2f}, d/b = {r['d_over_b']:.2f}")
    print(f"  standard calls (fmi2SetReal, fmi2DoStep, fmi2GetReal per FMU and step): "
          f"b/a = {r['b_standard_over_a']:.2f} (stepping only "
          f"{r['b_standard_stepping_over_a']:.2f})")
    rc = fig["cpu_ratios"]
    print(f"  on this process's CPU time (what other processes' load inflates least): b/a = "
          f"{rc['b_over_a']:.2f} (stepping only {rc['b_stepping_over_a']:.2f}), standard calls "
          f"b/a = {rc['b_standard_over_a']:.2f} (stepping only "
          f"{rc['b_standard_stepping_over_a']:.2f})")
    setup = fig["setup_ms"]
    print(f"  b is a later run in the process (each FMU file checked and extracted once per "
          f"process): {setup['later']:.1f} ms beside the stepping; the first run in a fresh "
          f"process (checking, extracting, loading the slaves) {setup['first']:.1f} ms, "
          f"b/a = {r['b_first_over_a']:.2f}")
    print(f"  10 s of ASTDTSMC nominal through the FMUs: {fig['wall_s_10s_astdtsmc']:.3f} s wall")
    for way, parts in fig["step_share_us"].items():
        _print_share(way, parts)
    print(f"  peak RSS of a {fig['rss_stop_time_s']:g} s streamed co-simulation: "
          f"{fig['peak_rss_mb_600s']:.1f} MB")
    if args.json:
        write_text(args.json, json.dumps({**fig, "plants": plant_fig}, indent=2), "--json")
    if args.page:
        command = (f"cartpole bench --stop-time {args.stop_time:g} --repeat {args.repeat} "
                   f"--rss-stop-time {args.rss_stop_time:g}")
        text = page(fig, command, args.page)
        if plant_fig is not None:                # the plants' table after the engines'
            text += "\n" + plants_markdown(plant_fig).split("\n", 1)[1]
        write_text(args.page, text, "--page")
    return 0


def page(fig: dict, command: str, written_to: str) -> str:
    """The figures of :func:`measure` as a results page: the command, the machine and its load
    while it ran, the table of rows and the ratios."""
    from cartpole.results.outputs import load_average, page_header

    r, rc = fig["ratios"], fig["cpu_ratios"]
    lines = [page_header(command, written_to), "# Speed: the cost of a step\n",
             f"Measured by `{command}` on {fig['machine']} (load average at the end "
             f"{load_average()}: other processes inflate every "
             f"row); case: {fig['case']}, median of {fig['repeat']} interleaved runs. What the "
             "rows measure is in [Speed](../explanation/speed.md).\n",
             "| row | us per step |", "|---|---:|"]
    lines += [f"| {LABELS[name]} | {fig['us_per_step'][name]:.2f} |" for name in LABELS]
    lines += ["", f"- b/a = {r['b_over_a']:.2f} (stepping only {r['b_stepping_over_a']:.2f}) "
              f"on the {fig['fmpy_path']} path, {r['b_standard_over_a']:.2f} with the standard "
              f"calls; on CPU time {rc['b_over_a']:.2f} and {rc['b_standard_over_a']:.2f}.",
              f"- c/b = {r['c_over_b']:.2f}, d/b = {r['d_over_b']:.2f}; a first run in a fresh "
              f"process b/a = {r['b_first_over_a']:.2f}.",
              f"- 10 s of ASTDTSMC through the FMUs: {fig['wall_s_10s_astdtsmc']:.3f} s of wall "
              f"time; peak RSS of a {fig['rss_stop_time_s']:g} s streamed co-simulation "
              f"{fig['peak_rss_mb_600s']:.1f} MB.", ""]
    return "\n".join(lines)
