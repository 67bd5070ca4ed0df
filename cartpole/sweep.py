"""Robustness studies at scale: many co-simulations of the two FMUs on Dask.

A study is a list of runs, each a method and a point in the space of initial
angle, plant parameter errors and disturbance. Each run co-simulates the very
FMUs of ``dist/``; a run's plant differs from the controller's nominal model by
the parameter errors. The runs go to a ``dask.distributed`` cluster (a
``LocalCluster``, one worker process per core, by default); the FMU files
travel to the workers as bytes (no shared file system), and each worker
extracts and instantiates each FMU once and resets the instances between runs.

Results are appended to ``DIR/results.csv`` as runs finish; ``--resume`` skips
the runs already there. A failing run (FMU error, NaN, invalid parameter) is a
row with its reason, not the end of the study.
"""
from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import sys
import tempfile
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

AXES = ("theta0_deg", "m_p_err_pct", "m_c_err_pct", "L_err_pct", "dist_amp", "dist_freq")
AXIS_DEFAULTS = {"theta0_deg": -60.0, "m_p_err_pct": 0.0, "m_c_err_pct": 0.0,
                 "L_err_pct": 0.0, "dist_amp": 0.0873, "dist_freq": 1.0}
RESULT_FIELDS = ("run", "method", *AXES, "ok", "success", "iae_x1", "iae_x3",
                 "max_abs_theta_deg", "max_abs_x_m", "final_theta_deg", "final_x_m", "reason")


@dataclass
class Study:
    """A robustness study.

    Parameters
    ----------
    methods : list of str
    grid : dict
        Axis -> list of values; the study is their product (with ``samples = 0``).
    ranges : dict
        Axis -> ``[low, high]``; with ``samples > 0`` the study draws that many
        points uniformly (seeded), per method.
    samples : int
    seed : int
    horizon : float
        Stop time of each run [s].
    theta_tol_deg, x_limit, settle_s : float
        Success: ``|theta| < theta_tol_deg`` and ``|x| < x_limit`` over the last
        ``settle_s`` seconds (and the run finished).
    """

    methods: list = field(default_factory=lambda: ["dsmc", "dtsmc", "adtsmc", "astdtsmc"])
    grid: dict = field(default_factory=dict)
    ranges: dict = field(default_factory=dict)
    samples: int = 0
    seed: int = 0
    horizon: float = 10.0
    theta_tol_deg: float = 2.0
    x_limit: float = 10.0
    settle_s: float = 2.0

    def __post_init__(self):
        import controller

        for m in self.methods:
            if m not in controller.METHODS:
                raise ValueError(f"method {m!r} is not allowed: choose from "
                                 f"{', '.join(controller.METHODS)}")
        for axis in list(self.grid) + list(self.ranges):
            if axis not in AXES:
                raise ValueError(f"axis {axis!r} is not allowed: choose from {', '.join(AXES)}")
        for axis, r in self.ranges.items():
            if len(r) != 2 or not r[0] <= r[1]:
                raise ValueError(f"range of {axis}={r!r} is not allowed: give [low, high]")
        if self.samples < 0 or (self.samples and self.grid):
            raise ValueError("give either a grid or samples > 0 with ranges, not both")
        if not (self.horizon > self.settle_s > 0):
            raise ValueError(f"horizon={self.horizon!r} and settle_s={self.settle_s!r} are not "
                             "allowed: they need horizon > settle_s > 0")

    @classmethod
    def from_file(cls, path) -> "Study":
        """Read a study from a TOML file (keys as the fields of :class:`Study`)."""
        with open(path, "rb") as f:
            data = tomllib.load(f)
        return cls(**data)

    def runs(self) -> list[dict]:
        """Every run, in a fixed order: ``{"run", "method", <axes>}``."""
        points = []
        if self.samples:
            rng = np.random.default_rng(self.seed)
            for _ in range(self.samples):
                points.append({a: float(rng.uniform(*self.ranges[a])) for a in self.ranges})
        else:
            axes = list(self.grid)
            points = [dict(zip(axes, values)) for values in
                      itertools.product(*(self.grid[a] for a in axes))] or [{}]
        out = []
        for method in self.methods:
            for p in points:
                run = {"method": method, **AXIS_DEFAULTS, **{k: float(v) for k, v in p.items()}}
                run["run"] = len(out)
                out.append(run)
        return out


def case_for(run: dict, horizon: float):
    """The co-simulation case of one run (raises ValueError for invalid values)."""
    from .case import Case

    nominal = {"m_p": 0.05, "m_c": 1.0, "L": 0.5}
    plant = {name: nominal[name] * (1.0 + run[f"{name}_err_pct"] / 100.0) for name in nominal}
    plant.update(theta0=math.radians(run["theta0_deg"]), d1_amp=run["dist_amp"],
                 d2_amp=run["dist_amp"], d_freq=run["dist_freq"])
    return Case(run["method"], "nominal", stop_time=horizon, plant=plant)


def score(result, study: Study) -> dict:
    theta = np.degrees(result["theta"])
    x = result["x"]
    late = result["t"] >= result["t"][-1] - study.settle_s
    from .results import indices
    idx = indices(result)
    finite = bool(np.isfinite(result.view("f8")).all())
    success = finite and bool(np.all(np.abs(theta[late]) < study.theta_tol_deg)
                              and np.all(np.abs(x[late]) < study.x_limit))
    return {"ok": True, "success": success, "iae_x1": idx["iae_x1"], "iae_x3": idx["iae_x3"],
            "max_abs_theta_deg": float(np.abs(theta).max()),
            "max_abs_x_m": float(np.abs(x).max()), "final_theta_deg": float(theta[-1]),
            "final_x_m": float(x[-1]), "reason": "" if finite else "non-finite result"}


# ---- worker side ------------------------------------------------------------

_WORKER_SIMS: dict = {}


def _fmu_files(blobs: dict) -> tuple[str, str]:
    """Write the FMU bytes once per worker process (keyed by content) and return paths."""
    paths = []
    for name in ("CartPoleController.fmu", "CartPolePlant.fmu"):
        data = blobs[name]
        digest = hashlib.sha256(data).hexdigest()[:16]
        path = Path(tempfile.gettempdir()) / f"cartpole_sweep_{os.getpid()}_{digest}" / name
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".part")
            tmp.write_bytes(data)
            tmp.replace(path)
        paths.append(str(path))
    return paths[0], paths[1]


def release_worker() -> int:
    """Close this process's FMU instances and delete its copies of the FMU files.

    A worker runs it when its process ends (a multiprocessing finalizer: Dask's worker
    processes leave through multiprocessing, which skips ``atexit``), so the extracted
    folders and the FMU copies do not stay in the temporary folder. Not while tasks
    run: a running task may be using the instances.
    """
    import shutil

    n = len(_WORKER_SIMS)
    while _WORKER_SIMS:
        _, sim = _WORKER_SIMS.popitem()
        try:
            sim.close()
        except Exception:
            pass
    for folder in Path(tempfile.gettempdir()).glob(f"cartpole_sweep_{os.getpid()}_*"):
        shutil.rmtree(folder, ignore_errors=True)
    return n


_RELEASE_REGISTERED = []


def _release_at_exit():
    if not _RELEASE_REGISTERED:
        import atexit
        from multiprocessing import util

        util.Finalize(None, release_worker, exitpriority=10)
        atexit.register(release_worker)            # a plain process (serial runs)
        _RELEASE_REGISTERED.append(True)


def _failed(row: dict, exc: Exception) -> dict:
    row.update({"ok": False, "success": False, "iae_x1": math.nan, "iae_x3": math.nan,
                "max_abs_theta_deg": math.nan, "max_abs_x_m": math.nan,
                "final_theta_deg": math.nan, "final_x_m": math.nan,
                "reason": f"{type(exc).__name__}: {exc}"[:500]})
    return row


def _simulation(case, ctrl: str, plnt: str):
    """This worker's instances of the two FMUs, reset for ``case`` (made once)."""
    from .master import CoSimulation

    key = (ctrl, plnt)
    _release_at_exit()
    sim = _WORKER_SIMS.get(key)
    if sim is not None:
        try:
            sim.reset(case)
            return sim
        except Exception:
            _WORKER_SIMS.pop(key).close()          # unusable: start afresh
    sim = CoSimulation(case, ctrl, plnt)
    _WORKER_SIMS[key] = sim
    return sim


def run_one(run: dict, study_dict: dict, blobs: dict) -> dict:
    """One run on a worker: reuse this process's FMU instances (reset), score, never raise."""
    study = Study(**study_dict)
    row = {k: run[k] for k in ("run", "method", *AXES)}
    try:
        case = case_for(run, study.horizon)
    except ValueError as exc:                      # an invalid parameter: recorded
        return _failed(row, exc)
    try:
        sim = _simulation(case, *_fmu_files(blobs))
        sim.run()
        row.update(score(sim.result(), study))
    except Exception as exc:                       # an FMU error, a fault: recorded
        return _failed(row, exc)
    return row


# ---- client side ------------------------------------------------------------

def local_cluster(workers: int | None = None):
    """A LocalCluster of one single-threaded worker process per core.

    The workers' statistical profiler is off: it samples the running task's stack every
    10 ms under the GIL and cost about 10 % of a run's CPU time here.
    """
    import dask
    from dask.distributed import LocalCluster

    with dask.config.set({"distributed.worker.profile.enabled": False}):
        return LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                            processes=True, dashboard_address=":0")


def _done_runs(path: Path, runs: list[dict]) -> set[int]:
    """The runs already in ``path``; rewrites it without a torn last line (a crash mid-write)."""
    if not path.exists():
        return set()
    by_id = {r["run"]: r for r in runs}
    done, kept = set(), []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        for row in reader:
            if None in row or None in row.values():
                continue                           # a torn line: run it again
            try:
                run = by_id[int(row["run"])]
                same = row["method"] == run["method"] and all(
                    math.isclose(float(row[a]), run[a], rel_tol=1e-12, abs_tol=1e-12)
                    for a in AXES)
            except (KeyError, ValueError):
                same = False
            if not same:
                raise ValueError(f"{path} holds a different study (run {row['run']}); "
                                 "use another --out or drop --resume")
            if run["run"] not in done:
                done.add(run["run"])
                kept.append(row)
    tmp = path.with_suffix(".csv.part")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RESULT_FIELDS)
        writer.writeheader()
        writer.writerows(kept)
    tmp.replace(path)
    return done


class Progress:
    """A one-line progress bar with the rate and the time left, on stderr."""

    def __init__(self, total: int, done: int = 0, stream=sys.stderr):
        self.total, self.done, self.stream = total, done, stream
        self.start, self.start_done = time.perf_counter(), done

    def update(self, n: int = 1):
        self.done += n
        elapsed = time.perf_counter() - self.start
        rate = (self.done - self.start_done) / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        width = 30
        filled = int(width * self.done / max(1, self.total))
        eta = "--" if math.isinf(left) else f"{left:5.0f} s"
        self.stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} "
                          f"{rate:6.2f} runs/s, {eta} left")
        self.stream.flush()

    def close(self):
        self.stream.write("\n")
        self.stream.flush()


def run_study(study: Study, out, workers: int | None = None, scheduler: str | None = None,
              resume: bool = False, controller_fmu="dist/CartPoleController.fmu",
              plant_fmu="dist/CartPolePlant.fmu", progress=True, stop_after: int | None = None,
              map_axes=None) -> dict:
    """Run ``study`` into ``out``; returns the summary table.

    ``stop_after`` stops (as an interruption would) after that many new results.
    """
    from dask.distributed import Client, as_completed

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.csv"
    runs = study.runs()
    if not resume and results.exists():
        results.unlink()
    done = _done_runs(results, runs) if resume else set()
    todo = [r for r in runs if r["run"] not in done]
    (out / "study.json").write_text(json.dumps(asdict(study), indent=2))
    blobs = {"CartPoleController.fmu": Path(controller_fmu).read_bytes(),
             "CartPolePlant.fmu": Path(plant_fmu).read_bytes()}
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = local_cluster(workers)
        client = Client(cluster)
    bar = Progress(len(runs), len(done)) if progress else None
    new = 0
    try:
        blobs_future = client.scatter(blobs, broadcast=True)
        study_dict = asdict(study)
        futures = {client.submit(run_one, r, study_dict, blobs_future, pure=False): r
                   for r in todo}
        header = not results.exists() or results.stat().st_size == 0
        with open(results, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=RESULT_FIELDS)
            if header:
                writer.writeheader()
            for future in as_completed(futures):
                try:
                    row = future.result()
                except Exception as exc:           # the worker died (e.g. a crash in an FMU)
                    run = futures[future]
                    row = _failed({k: run[k] for k in ("run", "method", *AXES)}, exc)
                writer.writerow(row)
                f.flush()
                new += 1
                if bar:
                    bar.update()
                if stop_after is not None and new >= stop_after:
                    raise KeyboardInterrupt
    finally:
        if bar:
            bar.close()
        client.close()
        if cluster is not None:
            cluster.close()
    return summarize(out, study, map_axes)


def read_results(path) -> list[dict]:
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            for k in RESULT_FIELDS:
                if k in ("method", "reason"):
                    continue
                if k in ("ok", "success"):
                    r[k] = r[k] == "True"
                elif k == "run":
                    r[k] = int(r[k])
                else:
                    r[k] = float(r[k])
            rows.append(r)
    return sorted(rows, key=lambda r: r["run"])


def summarize(out, study: Study, map_axes=None) -> dict:
    """The table (success rate, IAE quantiles per method) as Markdown and CSV, and the plots."""
    out = Path(out)
    rows = read_results(out / "results.csv")
    table = {}
    for m in study.methods:
        mine = [r for r in rows if r["method"] == m]
        iae = np.array([r["iae_x1"] for r in mine if r["ok"]])
        q = np.quantile(iae, [0.1, 0.5, 0.9]) if len(iae) else [math.nan] * 3
        table[m] = {"runs": len(mine), "failed": sum(not r["ok"] for r in mine),
                    "success_rate": (sum(r["success"] for r in mine) / len(mine)) if mine else 0.0,
                    "iae_x1_p10": float(q[0]), "iae_x1_p50": float(q[1]),
                    "iae_x1_p90": float(q[2])}
    lines = ["| method | runs | failed | success rate | IAE x1 p10 | p50 | p90 |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for m, t in table.items():
        lines.append(f"| {m} | {t['runs']} | {t['failed']} | {t['success_rate']:.3f} | "
                     f"{t['iae_x1_p10']:.3f} | {t['iae_x1_p50']:.3f} | {t['iae_x1_p90']:.3f} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    plot_study(rows, study, out, map_axes)
    return table


def plot_study(rows, study: Study, out: Path, map_axes=None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    varied = [a for a in AXES if len({r[a] for r in rows}) > 1]
    axes = list(map_axes or varied[:2])
    if len(axes) == 2:
        fig, grid = plt.subplots(1, len(study.methods), figsize=(4 * len(study.methods), 3.6),
                                 squeeze=False)
        for ax, m in zip(grid[0], study.methods):
            mine = [r for r in rows if r["method"] == m]
            for ok, color, label in ((True, "tab:green", "balanced"),
                                     (False, "tab:red", "not balanced")):
                pts = [(r[axes[0]], r[axes[1]]) for r in mine if r["success"] == ok]
                if pts:
                    ax.scatter(*zip(*pts), c=color, s=12, label=label)
            ax.set_title(m.upper())
            ax.set_xlabel(axes[0])
            ax.set_ylabel(axes[1])
        grid[0][0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "success_map.png", dpi=100)
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for m in study.methods:
        iae = [r["iae_x1"] for r in rows if r["method"] == m and r["ok"]]
        if iae:
            ax.hist(iae, bins=30, alpha=0.5, label=m.upper())
    ax.set_xlabel("IAE of x1 [deg s]")
    ax.set_ylabel("runs")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "iae_distribution.png", dpi=100)
    plt.close(fig)


def bench(runs: int = 40, horizon: float = 10.0, workers: int = 2, repeats: int = 3,
          controller_fmu="dist/CartPoleController.fmu", plant_fmu="dist/CartPolePlant.fmu"):
    """Throughput [runs/s] of one study serially in this process and on a LocalCluster.

    The serial and the warm-cluster passes alternate ``repeats`` times in one run (the
    machine's speed drifts; alternating keeps the ratio fair) and the medians are printed;
    ``end_to_end`` is one :func:`run_study` with the cluster's start-up included.
    """
    from dask.distributed import Client

    study = Study(methods=["astdtsmc"], ranges={"theta0_deg": [-60.0, 60.0]}, samples=runs,
                  seed=0, horizon=horizon)
    sd = asdict(study)
    blobs = {"CartPoleController.fmu": Path(controller_fmu).read_bytes(),
             "CartPolePlant.fmu": Path(plant_fmu).read_bytes()}
    run_one(study.runs()[0], sd, blobs)                      # this process loads the FMUs
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        run_study(study, tmp, workers=workers, controller_fmu=controller_fmu,
                  plant_fmu=plant_fmu, progress=False)
        end_to_end = runs / (time.perf_counter() - t)
    serial, warm = [], []
    for _ in range(repeats):
        t = time.perf_counter()                   # no cluster in this process meanwhile
        for r in study.runs():
            run_one(r, sd, blobs)
        serial.append(runs / (time.perf_counter() - t))
        with local_cluster(workers) as cluster, Client(cluster) as client:
            bf = client.scatter(blobs, broadcast=True)
            client.gather([client.submit(run_one, r, sd, bf, pure=False)
                           for r in study.runs()[:workers]])      # each worker loads the FMUs
            t = time.perf_counter()
            client.gather([client.submit(run_one, r, sd, bf, pure=False)
                           for r in study.runs()])
            warm.append(runs / (time.perf_counter() - t))
    release_worker()                               # this process's own instances
    s, w = float(np.median(serial)), float(np.median(warm))
    print(f"{runs} runs of {horizon:g} s, medians of {repeats} alternating passes: serial "
          f"{s:.2f} runs/s; LocalCluster({workers}) {w:.2f} runs/s warm (ratio {w / s:.2f}); "
          f"{end_to_end:.2f} runs/s end to end with the cluster's start-up "
          f"(ratio {end_to_end / s:.2f})")
    return {"serial": s, "warm": w, "end_to_end": end_to_end, "ratio": w / s}


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="sweep throughput benchmark")
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--horizon", type=float, default=10.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    a = parser.parse_args()
    # Through the package, not __main__: the workers unpickle cartpole.sweep.run_one.
    from cartpole.sweep import bench as package_bench
    package_bench(a.runs, a.horizon, a.workers, a.repeats)
