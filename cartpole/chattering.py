"""Chattering of ASTDTSMC's super-twisting term: explicit against implicit discretization.

Both discretizations at ``Ts`` = 1, 5 and 10 ms, on both paper scenarios (through the
two FMUs, communication step = ``Ts``, plant RK4 at 0.25 ms) and on the rig preset
``catch`` (the HIL master on the sim rig, virtual clock, rate ``1/Ts``, with the
amplifier's force limit given to the controller). Extra rows of ``indices.csv``
(method ``astdtsmc`` or ``astdtsmc-implicit``) and the figure ``chattering.png``.
"""
from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from .case import Case
from .master import cosimulate
from .results import FIELDS, as_result, chattering, indices, write_csv

SAMPLE_PERIODS = (1e-3, 5e-3, 1e-2)
VARIANTS = {"astdtsmc": 1, "astdtsmc-implicit": 2}   # method label -> FMU discretization
SCENARIOS = ("nominal", "robust")
RIG_SCENARIO = "rig-catch"
RK4_STEP = 2.5e-4


def rig_force_limit() -> float:
    """The sim rig's largest force [N]: full DAC voltage through the amplifier, at standstill."""
    from plant.rig import RigParams

    return RigParams().max_force


def _rig_result(log_path, Ts) -> np.ndarray:
    """A HIL log as a result array; ``S1``, ``S2``, ``z`` recomputed from the logged
    estimates with the rig preset's gains (the FMU's ``beta_hat`` and ``w`` are not logged)."""
    import controller
    from .hil.master import read_log
    from .hil.presets import RIG_GAINS

    cols = read_log(log_path)
    params = controller.preset("astdtsmc", Ts=Ts, **RIG_GAINS)
    n = len(cols["t"])
    rows = np.full((n, len(FIELDS)), math.nan)
    for i in range(n):
        th, om, x, v = cols["theta"][i], cols["omega"][i], cols["x"][i], cols["v"][i]
        S1, S2, z = controller.sliding_surfaces(th, om, x, v, params)
        rows[i, :9] = (cols["t"][i], th, om, x, v, cols["u_applied"][i], S1, S2, z)
    return as_result(rows)


def run_rig(method: str, Ts: float, stop_time: float, controller_fmu, log_path) -> tuple:
    """The rig preset ``catch`` for one variant; returns ``(result, stop_reason)``."""
    from .hil.master import HilConfig, run_hil

    cfg = HilConfig(rig="sim", controller=str(controller_fmu), preset="catch", rate=1.0 / Ts,
                    duration=stop_time, log=str(log_path), clock="virtual", plots=False,
                    discretization=VARIANTS[method], u_max=rig_force_limit())
    summary = run_hil(cfg)
    return _rig_result(log_path, Ts), summary["stop_reason"]


def run_chattering(out: Path, stop_time: float, controller_fmu, plant_fmu, progress=None,
                   reuse: dict | None = None) -> dict:
    """Every variant, scenario and ``Ts``; returns ``{(scenario, method, Ts): (result, note)}``.

    ``reuse``: ``{(scenario, method): result}`` of runs already made at 1 ms (the main study).
    """
    runs = out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    found = {}
    jobs = [(sc, m, Ts) for sc in (*SCENARIOS, RIG_SCENARIO) for m in VARIANTS
            for Ts in SAMPLE_PERIODS]
    for i, (sc, m, Ts) in enumerate(jobs, 1):
        ms = f"{Ts * 1e3:g}ms"
        if sc == RIG_SCENARIO:
            res, note = run_rig(m, Ts, stop_time, controller_fmu, runs / f"{sc}_{m}_{ms}.csv")
        elif reuse and Ts == 1e-3 and (sc, m) in reuse:
            res, note = reuse[sc, m], ""
        else:
            case = Case("astdtsmc", sc, stop_time=stop_time, step=Ts,
                        substeps=int(round(Ts / RK4_STEP)),
                        gains={"discretization": VARIANTS[m]})
            res, note = cosimulate(case, controller_fmu, plant_fmu), ""
            write_csv(res, runs / f"{sc}_{m}_{ms}.csv")
        found[sc, m, Ts] = (res, note)
        if progress:
            print(f"[chattering {i}/{len(jobs)}] {sc:9s} {m:17s} Ts={ms}", file=progress,
                  flush=True)
    return found


def rows(found: dict) -> list[dict]:
    """Rows of ``indices.csv``: the indices and the chattering measures."""
    out = []
    for (sc, m, Ts), (res, _) in found.items():
        idx = indices(res)
        if sc == RIG_SCENARIO:
            idx["beta_hat_end"] = math.nan
        out.append({"scenario": sc, "method": m, "Ts": Ts, **idx, **chattering(res)})
    return out


def report_lines(found: dict, table: list[dict], smoothest: tuple) -> list[str]:
    """The report's section: the table, the targets checked, the figure.

    ``table``: rows of ``indices.csv`` holding at least those of ``found``;
    ``smoothest``: ``(method, TV per s, RMS above 50 Hz, S1 band)`` of the smoothest
    boundary-layer law on the nominal scenario.
    """
    by = {(r["scenario"], r["method"], r["Ts"]): r for r in table}
    L = ["## Chattering: explicit against implicit super-twisting\n",
         "ASTDTSMC with the paper's explicit (forward Euler) super-twisting term and with the "
         "implicit one (`discretization = 2`: backward Euler in closed form, the perturbation "
         "over the last sample in the prediction, conditioned on a force limit; see "
         "`controller.ASTDTSMC`). Measured past the first swing (t >= 1 s): total variation "
         "of u per second, RMS of the held force above 50 Hz, and the band of S1 (max |S1| "
         "over the last half). The rig rows run the HIL master on the sim rig (virtual "
         f"clock, preset `catch`, force limit {rig_force_limit():.2f} N given to the "
         "controller); their S1 is recomputed from the logged estimates.\n",
         "| scenario | Ts [ms] | method | TV u [N/s] | RMS u > 50 Hz [N] | S1 band [rad/s] | "
         "IAE x1 | IAE x3 | note |",
         "|---|---:|---|---:|---:|---:|---:|---:|---|"]
    for (sc, m, Ts), (_, note) in found.items():
        r = by[sc, m, Ts]
        L.append(f"| {sc} | {Ts * 1e3:g} | {m} | {r['u_tv_per_s']:.4g} | "
                 f"{r['u_rms_above_50hz']:.3g} | {r['s1_band']:.3g} | {r['iae_x1']:.4g} | "
                 f"{r['iae_x3']:.4g} | {note} |")
    L.append("")
    key = ("nominal", "astdtsmc-implicit", 1e-3)
    if key in by and ("nominal", "astdtsmc", 1e-3) in by:
        imp, exp = by[key], by["nominal", "astdtsmc", 1e-3]
        name, tv_smooth, rms_smooth, band_smooth = smoothest
        ratio = imp["u_tv_per_s"] / tv_smooth
        iae = (imp["iae_x1"] - exp["iae_x1"]) / exp["iae_x1"] * 100
        L.append(f"- Targets at Ts = 1 ms, nominal: the implicit law's TV of u is "
                 f"{imp['u_tv_per_s']:.3g} N/s against the explicit law's "
                 f"{exp['u_tv_per_s']:.3g} N/s, and {ratio:.2f} times that of {name.upper()}, "
                 f"the smoothest boundary-layer law ({tv_smooth:.3g} N/s, same measure; target "
                 f"<= 2: {'met' if ratio <= 2 else 'not met'}). Above 50 Hz the implicit "
                 f"force has an RMS of {imp['u_rms_above_50hz']:.3g} N against "
                 f"{rms_smooth:.3g} N for {name.upper()}: what TV still counts is the "
                 f"slow force that follows the scenario's perturbation, which the implicit "
                 f"law rejects more tightly (S1 band {imp['s1_band']:.2g} rad/s against "
                 f"{band_smooth:.2g}), not a limit cycle. Its IAE of x1 is {iae:+.2f} % of the "
                 f"explicit law's (target within 5 %: {'met' if abs(iae) <= 5 else 'not met'}).")
        L.append("- Over the whole run, first swing included, the total variation is "
                 f"{imp['u_total_variation']:.0f} N (explicit {exp['u_total_variation']:.0f} N): "
                 "the swing from -60 degrees needs a large force either way, and ASTDTSMC's "
                 "gains make it larger than the boundary-layer laws'; that part is not "
                 "chattering.")
    for sc in (*SCENARIOS, RIG_SCENARIO):
        if (sc, "astdtsmc-implicit", 1e-2) not in found:
            continue
        res, note = found[sc, "astdtsmc-implicit", 1e-2]
        ref = found[sc, "astdtsmc", 1e-3][0]
        tail = res["t"] >= res["t"][-1] - 2.0
        worst = float(np.degrees(np.abs(res["theta"][tail]).max()))
        L.append(f"- At Ts = 10 ms, {sc}: the implicit law keeps |theta| <= {worst:.2f} deg "
                 f"over the last 2 s and ends at {np.degrees(res['theta'][-1]):.2f} deg "
                 f"(explicit at 1 ms: {np.degrees(ref['theta'][-1]):.2f} deg"
                 f"{'; the offset is the perturbed equilibrium' if sc in SCENARIOS else ''})"
                 f"{f', {note}' if note else ''}.")
    rig = [(by[RIG_SCENARIO, m, 1e-3]) for m in VARIANTS if (RIG_SCENARIO, m, 1e-3) in by]
    if len(rig) == 2:
        L.append(f"- On the rig preset the implicit law does not remove the chattering (TV "
                 f"{rig[1]['u_tv_per_s']:.4g} against {rig[0]['u_tv_per_s']:.4g} N/s at 1 ms): "
                 f"there S1 is built from quantized encoder counts and filtered differences, "
                 f"its sampled band ({rig[1]['s1_band']:.2g} rad/s) lies far outside the "
                 f"implicit law's linear zone (|S1 + Ts v| <= Ts^2 k2, about 1e-6 at 1 ms), so "
                 f"it switches like the explicit one. An implicit discretization removes the "
                 f"chattering the sampling makes, not the one the measurement noise makes.")
    L.append("\n![chattering](chattering.png)\n")
    return L


def plot(found: dict, table: list[dict], out: Path) -> Path:
    """``chattering.png``; ``table``: rows of ``indices.csv`` holding those of ``found``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {(r["scenario"], r["method"], r["Ts"]): r for r in table}
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    ax = axes[0]
    for sc, style in zip((*SCENARIOS, RIG_SCENARIO), ("-", "--", ":")):
        for m, color in zip(VARIANTS, ("tab:red", "tab:blue")):
            tv = [by[sc, m, Ts]["u_tv_per_s"] for Ts in SAMPLE_PERIODS]
            ax.semilogy([Ts * 1e3 for Ts in SAMPLE_PERIODS], tv, style, marker="o", color=color,
                        label=f"{sc}, {m}")
    ax.set_xlabel("Ts [ms]")
    ax.set_ylabel("TV of u, t >= 1 s [N/s]")
    ax.legend(fontsize=6)
    ax.grid(True, alpha=0.3)
    for ax, Ts in zip(axes[1:], (1e-3, 1e-2)):
        for m, color in zip(VARIANTS, ("tab:red", "tab:blue")):
            r = found["nominal", m, Ts][0]
            win = (r["t"] >= 6.0) & (r["t"] <= 6.1)
            ax.step(r["t"][win], r["u"][win], where="post", color=color, lw=0.9, label=m)
        ax.set_title(f"nominal, Ts = {Ts * 1e3:g} ms: u over 100 ms", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("u [N]")
        ax.legend(fontsize=7)
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path = out / "chattering.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
