"""Chattering of ASTDTSMC's super-twisting term: explicit against implicit discretization.

Both discretizations at ``Ts`` = 1, 5 and 10 ms, on both paper scenarios (through the
two FMUs, communication step = ``Ts``, plant RK4 at 0.25 ms) and on the rig preset
``catch`` (the HIL master on the sim rig, virtual clock, rate ``1/Ts``, with the
amplifier's force limit given to the controller, and the paper's super-twisting term:
the preset's boundary layer ``phi_st`` is set to 0, so that only the discretization
differs). Extra rows of ``indices.csv``
(method ``astdtsmc`` or ``astdtsmc-implicit``) and the figure ``chattering.png``.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

import controller

from cartpole.cosim.case import Case
from cartpole.hil.presets import PRESETS
from cartpole.cosim.master import cosimulate
from cartpole.results.plotting import figure
from cartpole.results.records import (FIELDS, as_result, chattering, indices, late_start, tail,
                                      write_csv)

# Shared with cartpole.studies.reproduce, which runs this study: its sample period, the
# default communication step of a Case, and the stretch that shows where a run settled.
STUDY_TS = {f.name: f.default for f in dataclasses.fields(Case)}["step"]
TAIL_S = 2.0                 # "settled": what the last 2 s of a run show

__all__ = ["STUDY_TS", "TAIL_S", "row_of", "SAMPLE_PERIODS", "VARIANTS", "SCENARIOS", "RIG_SCENARIO", "rig_force_limit",
           "run_file", "run_rig", "run_chattering", "rows", "after", "summary", "report_lines",
           "plot"]

SAMPLE_PERIODS = (1e-3, 5e-3, 1e-2)
# method label -> the FMU's discretization code: "astdtsmc" is the paper's explicit law
VARIANTS = {("astdtsmc" if name == "explicit" else f"astdtsmc-{name}"): code
            for code, name in controller.DISCRETIZATION_CODES.items()}
SCENARIOS = ("nominal", "robust")
RIG_SCENARIO = "rig-catch"
RK4_STEP = 2.5e-4


def rig_force_limit() -> float:
    """The sim rig's largest force [N]: full DAC voltage through the amplifier, at standstill."""
    from plant.rig import RigParams

    return RigParams().max_force


# How the rig preset's velocities are estimated, in the report's words.
_ESTIMATES = {"difference": "filtered differences", "kalman": "Kalman-filtered estimates",
              "model": "the model filter's estimates"}


def _rig_result(log_path, Ts) -> np.ndarray:
    """A HIL log as a result array; ``S1``, ``S2``, ``z`` recomputed from the logged
    estimates with the rig preset's gains (the FMU's ``beta_hat`` and ``w`` are not logged)."""
    import controller
    from cartpole.hil.master import read_log
    from cartpole.hil.presets import RIG_GAINS

    cols = read_log(log_path)
    params = controller.preset("astdtsmc", Ts=Ts, **RIG_GAINS)
    n = len(cols["t"])
    rows = np.full((n, len(FIELDS)), math.nan)
    for i in range(n):
        th, om, x, v = cols["theta"][i], cols["omega"][i], cols["x"][i], cols["v"][i]
        S1, S2, z = controller.sliding_surfaces(th, om, x, v, params)
        rows[i, :9] = (cols["t"][i], th, om, x, v, cols["u_applied"][i], S1, S2, z)
    return as_result(rows)


def run_file(scenario: str, method: str, Ts: float) -> str:
    """The name of a chattering run's CSV under ``runs/``."""
    return f"{scenario}_{method}_{Ts * 1e3:g}ms.csv"


def run_rig(method: str, Ts: float, stop_time: float, controller_fmu, log_path) -> tuple:
    """The rig preset ``catch`` for one variant, with the paper's super-twisting term
    (``phi_st = 0``: only the discretization differs); returns ``(result, stop_reason)``."""

    from cartpole.hil.master import HilConfig, run_hil

    preset = dataclasses.replace(PRESETS["catch"], gains={**PRESETS["catch"].gains,
                                                          "phi_st": 0.0})
    cfg = HilConfig(rig="sim", controller=str(controller_fmu), preset=preset, rate=1.0 / Ts,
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
            res, note = run_rig(m, Ts, stop_time, controller_fmu, runs / run_file(sc, m, Ts))
        elif reuse and Ts == 1e-3 and (sc, m) in reuse:
            res, note = reuse[sc, m], ""
        else:
            case = Case("astdtsmc", sc, stop_time=stop_time, step=Ts,
                        substeps=int(round(Ts / RK4_STEP)),
                        gains={"discretization": VARIANTS[m]})
            res, note = cosimulate(case, controller_fmu, plant_fmu), ""
            write_csv(res, runs / run_file(sc, m, Ts))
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


def after(stop_time: float) -> float:
    """Where the chattering measures start in a run of ``stop_time`` seconds."""
    return late_start(stop_time)


def row_of(rows: list[dict], scenario: str, method: str, Ts: float = STUDY_TS) -> dict:
    """The one row of ``rows`` for ``scenario``, ``method`` and sample period ``Ts``."""
    found = [r for r in rows if r["scenario"] == scenario and r["method"] == method
             and math.isclose(float(r["Ts"]), Ts, rel_tol=1e-9)]
    if len(found) != 1:
        raise KeyError(f"{len(found)} rows for scenario={scenario!r}, method={method!r}, "
                       f"Ts={Ts!r}: expected exactly one")
    return found[0]


def _row(table, sc, m, Ts):
    return row_of(table, sc, m, Ts)


def _linear_zone(Ts: float) -> float:
    """Half-width of the implicit law's linear zone at the rig's gains, ``Ts^2 L2`` [rad/s]."""
    import controller
    from cartpole.hil.presets import RIG_GAINS

    return Ts ** 2 * controller.preset("astdtsmc", Ts=Ts, **RIG_GAINS).L2


def _settle_text(res) -> str:
    """What the last 2 s of ``res`` show, in words that hold for this run."""
    tl = tail(res, TAIL_S)
    text = f"keeps |theta| <= {tl['theta_max_deg']:.1f} deg over the last {tl['window']:g} s"
    if tl["at_rest"]:
        return text + f", at rest near {tl['theta_mean_deg']:.1f} deg, off the origin (E8)"
    if tl["whole_run"]:
        return text + ", which is the whole run: too short to show where it settles"
    return text + f", not at rest (|omega| up to {tl['omega_max_deg']:.0f} deg/s)"


def summary(found: dict, table: list[dict]) -> list[str]:
    """The results page's lines on the chattering study: the nominal table and the findings."""
    need = [("nominal", m, Ts) for m in VARIANTS for Ts in SAMPLE_PERIODS]
    if any(k not in found for k in need):
        return []
    t_end = found[need[0]][0]["t"][-1]
    start = after(t_end)
    L = [f"Past t = {start:g} s, nominal:\n",
         "| Ts | TV of u, explicit [N/s] | implicit | RMS of u above 50 Hz, explicit [N] | "
         "implicit | IAE x1 explicit [deg s] | implicit |",
         "|---|---:|---:|---:|---:|---:|---:|"]
    for Ts in SAMPLE_PERIODS:
        e, i = (_row(table, "nominal", m, Ts) for m in VARIANTS)
        L.append(f"| {Ts * 1e3:g} ms | {e['u_tv_per_s']:.3g} | {i['u_tv_per_s']:.3g} | "
                 f"{e['u_rms_above_50hz']:.3g} | {i['u_rms_above_50hz']:.2g} | "
                 f"{e['iae_x1']:.2f} | {i['iae_x1']:.2f} |")
    L.append("")
    exp, imp = (_row(table, "nominal", m, STUDY_TS) for m in VARIANTS)
    iae = (imp["iae_x1"] - exp["iae_x1"]) / exp["iae_x1"] * 100
    slow = {sc: _settle_text(found[sc, "astdtsmc-implicit", SAMPLE_PERIODS[-1]][0])
            for sc in SCENARIOS if (sc, "astdtsmc-implicit", SAMPLE_PERIODS[-1]) in found}
    L.append(f"- IAE of x1 within 5 % of the explicit law's: "
             f"{'met' if abs(iae) <= 5 else 'not met'} ({iae:+.2f} % at "
             f"{STUDY_TS * 1e3:g} ms). At {SAMPLE_PERIODS[-1] * 1e3:g} ms, "
             + "; ".join(f"{sc}: the implicit law {text}" for sc, text in slow.items()) + ".")
    boundary = [m for m in ("dsmc", "dtsmc", "adtsmc")
                if any(r["scenario"] == "nominal" and r["method"] == m for r in table)]
    if boundary:
        smooth = min((_row(table, "nominal", m, STUDY_TS) for m in boundary),
                     key=lambda r: r["u_tv_per_s"])
        name, ratio = smooth["method"].upper(), imp["u_tv_per_s"] / smooth["u_tv_per_s"]
        rms = imp["u_rms_above_50hz"] / smooth["u_rms_above_50hz"]
        alike = 0.5 <= rms <= 2
        text = (f"- TV of u at most 2x the smoothest boundary-layer law's: "
                f"{'met' if ratio <= 2 else '**not met**'} by TV, {imp['u_tv_per_s']:.3g} N/s "
                f"against {name}'s {smooth['u_tv_per_s']:.3g} N/s ({ratio:.2f}x). Above 50 Hz "
                f"the two are {'alike' if alike else 'not alike'} "
                f"({imp['u_rms_above_50hz']:.2g} N against {smooth['u_rms_above_50hz']:.2g} N "
                f"RMS)")
        resting = tail(found["nominal", "astdtsmc-implicit", STUDY_TS][0], TAIL_S)["at_rest"]
        if alike and resting and imp["s1_band"] < smooth["s1_band"]:
            text += (f": the TV left is the slow force that follows the scenario's "
                     f"perturbation, which the implicit law rejects more tightly (`S1` band "
                     f"{imp['s1_band']:.1g} against {smooth['s1_band']:.1g} rad/s)")
        early = imp["u_total_variation"] - imp["u_tv_per_s"] * (t_end - start)
        dsmc = [r for r in table if r["scenario"] == "nominal" and r["method"] == "dsmc"]
        text += (f". Over the whole run the total variation is {imp['u_total_variation']:.0f} N "
                 f"against {exp['u_total_variation']:.0f} N explicit"
                 + (f" and {dsmc[0]['u_total_variation']:.0f} N for DSMC" if dsmc else "")
                 + (f"; {early / imp['u_total_variation']:.0%} of it before t = {start:g} s"
                    + (", in the first swing" if resting else "")
                    if early > 0.5 * imp["u_total_variation"] else "")
                 + ".")
        L.append(text)
    rig = [(RIG_SCENARIO, m, STUDY_TS) for m in VARIANTS]
    if all(k in found for k in rig):
        e, i = (_row(table, *k) for k in rig)
        zone = _linear_zone(STUDY_TS)
        removed = i["u_tv_per_s"] < 0.1 * e["u_tv_per_s"]
        text = (f"- On the rig preset (HIL on the sim rig) the implicit law "
                f"{'removes' if removed else 'does **not** remove'} the chattering (TV "
                f"{i['u_tv_per_s']:.4g} against {e['u_tv_per_s']:.4g} N/s at "
                f"{STUDY_TS * 1e3:g} ms)")
        nominal_removed = imp["u_tv_per_s"] < 0.1 * exp["u_tv_per_s"]
        if not removed and nominal_removed and i["s1_band"] > 100 * zone:
            text += (f": `S1` there comes from quantized encoder counts and "
                     f"{_ESTIMATES[PRESETS['catch'].estimator]}, and its sampled band ({i['s1_band']:.2g} rad/s) lies far "
                     f"outside the implicit law's linear zone (`Ts^2 L2` = {zone:.0e} rad/s at "
                     f"{STUDY_TS * 1e3:g} ms), so it switches like the explicit law. An implicit "
                     f"discretization removes the chattering the sampling makes, not the one "
                     f"measurement noise makes")
        L.append(text + ".")
    L.append("")
    return L


def report_lines(found: dict, table: list[dict], smoothest: tuple) -> list[str]:
    """The report's section: every row of the study, the targets checked, the figure.

    ``table``: rows of ``indices.csv`` holding at least those of ``found``;
    ``smoothest``: ``(method, row)`` of the smoothest boundary-layer law on the nominal
    scenario at the study's ``Ts``.
    """
    t_end = next(iter(found.values()))[0]["t"][-1]
    start = after(t_end)
    L = ["## Chattering: explicit against implicit super-twisting\n",
         "ASTDTSMC with the paper's explicit (forward Euler) super-twisting term and with the "
         "implicit one (`discretization = 2`: backward Euler in closed form, the perturbation "
         "over the last sample in the prediction, conditioned on a force limit; see "
         f"`controller.ASTDTSMC`). Measured past t = {start:g} s "
         + ("(after the first swing)" if start >= 1.0 else
            "(half of this short run: the first swing may not be over)") + ": total "
         "variation of u per second, RMS of the held force above 50 Hz, the fraction of "
         "steps of u that change direction, and the band of S1 (max |S1| over the last half). "
         "The rig rows run the HIL master on the sim rig (virtual "
         f"clock, preset `catch`, force limit {rig_force_limit():.2f} N given to the "
         "controller); their S1 is recomputed from the logged estimates.\n",
         "| scenario | Ts [ms] | method | TV u [N/s] | RMS u > 50 Hz [N] | reversals | "
         "S1 band [rad/s] | IAE x1 [deg s] | IAE x3 [m s] | note |",
         "|---|---:|---|---:|---:|---:|---:|---:|---:|---|"]
    for (sc, m, Ts), (_, note) in found.items():
        r = _row(table, sc, m, Ts)
        L.append(f"| {sc} | {Ts * 1e3:g} | {m} | {r['u_tv_per_s']:.4g} | "
                 f"{r['u_rms_above_50hz']:.3g} | {r['u_reversals']:.2f} | {r['s1_band']:.3g} | "
                 f"{r['iae_x1']:.4g} | {r['iae_x3']:.4g} | {note} |")
    L.append("")
    key = ("nominal", "astdtsmc-implicit", STUDY_TS)
    if key in found and ("nominal", "astdtsmc", STUDY_TS) in found:
        imp, exp = _row(table, *key), _row(table, "nominal", "astdtsmc", STUDY_TS)
        name, smooth = smoothest
        ratio = imp["u_tv_per_s"] / smooth["u_tv_per_s"]
        iae = (imp["iae_x1"] - exp["iae_x1"]) / exp["iae_x1"] * 100
        L.append(f"- Targets at Ts = {STUDY_TS * 1e3:g} ms, nominal: the implicit law's TV of u "
                 f"is {imp['u_tv_per_s']:.3g} N/s against the explicit law's "
                 f"{exp['u_tv_per_s']:.3g} N/s, and {ratio:.2f} times that of {name.upper()}, "
                 f"the smoothest boundary-layer law ({smooth['u_tv_per_s']:.3g} N/s, same "
                 f"measure; target <= 2: {'met' if ratio <= 2 else 'not met'}). Its force "
                 f"changes direction at {imp['u_reversals']:.0%} of the steps (explicit: "
                 f"{exp['u_reversals']:.0%}; {name.upper()}: {smooth['u_reversals']:.0%}); above "
                 f"50 Hz its RMS is {imp['u_rms_above_50hz']:.3g} N against "
                 f"{smooth['u_rms_above_50hz']:.3g} N for {name.upper()}; S1 band "
                 f"{imp['s1_band']:.2g} rad/s against {smooth['s1_band']:.2g}. Its IAE of x1 is "
                 f"{iae:+.2f} % of the explicit law's (target within 5 %: "
                 f"{'met' if abs(iae) <= 5 else 'not met'}).")
        early = imp["u_total_variation"] - imp["u_tv_per_s"] * (t_end - start)
        L.append(f"- Over the whole run the total variation is {imp['u_total_variation']:.0f} N "
                 f"(explicit {exp['u_total_variation']:.0f} N), {early:.0f} N of it before "
                 f"t = {start:g} s.")
    slow = SAMPLE_PERIODS[-1]
    for sc in (*SCENARIOS, RIG_SCENARIO):
        if (sc, "astdtsmc-implicit", slow) not in found:
            continue
        res, note = found[sc, "astdtsmc-implicit", slow]
        L.append(f"- At Ts = {slow * 1e3:g} ms, {sc}: the implicit law {_settle_text(res)}; it "
                 f"ends at {np.degrees(res['theta'][-1]):.2f} deg"
                 f"{f' ({note})' if note else ''}.")
    rig = [_row(table, RIG_SCENARIO, m, STUDY_TS) for m in VARIANTS
           if (RIG_SCENARIO, m, STUDY_TS) in found]
    if len(rig) == 2:
        L.append(f"- Rig preset at {STUDY_TS * 1e3:g} ms: TV {rig[1]['u_tv_per_s']:.4g} N/s "
                 f"implicit against {rig[0]['u_tv_per_s']:.4g} explicit, reversals "
                 f"{rig[1]['u_reversals']:.0%} against {rig[0]['u_reversals']:.0%}, S1 band "
                 f"{rig[1]['s1_band']:.2g} rad/s against the implicit law's linear zone of "
                 f"{_linear_zone(STUDY_TS):.0e} rad/s.")
    L.append("\n![chattering](chattering.png)\n")
    return L


def plot(found: dict, table: list[dict], out: Path) -> Path:
    """``chattering.png``; ``table``: rows of ``indices.csv`` holding those of ``found``.

    Left: TV of u past the first swing against ``Ts``; middle and right: 100 ms of the
    nominal force at the fastest and slowest ``Ts``, late in the run. One legend, below.
    """
    t_end = next(iter(found.values()))[0]["t"][-1]
    path = out / "chattering.png"
    with figure(path, 110, 1, 3, figsize=(13, 4.6), layout="constrained") as (fig, axes):
        _draw(found, table, t_end, fig, axes)
    return path


def _draw(found, table, t_end, fig, axes) -> None:
    """The three panels of :func:`plot` and its legend."""
    ax = axes[0]
    colors = dict(zip(VARIANTS, ("tab:red", "tab:blue")))
    for sc, style in zip((*SCENARIOS, RIG_SCENARIO), ("-", "--", ":")):
        for m in VARIANTS:
            tv = [_row(table, sc, m, Ts)["u_tv_per_s"] for Ts in SAMPLE_PERIODS]
            ax.semilogy([Ts * 1e3 for Ts in SAMPLE_PERIODS], tv, style, marker="o",
                        color=colors[m], label=f"{sc}, {m}")
    ax.set_title(f"TV of u past t = {after(t_end):g} s", fontsize=9)
    ax.set_xlabel("Ts [ms]")
    ax.set_ylabel("TV of u per second [N/s]")
    ax.grid(True, alpha=0.3)
    t0 = round(0.6 * t_end, 3)
    for ax, Ts in zip(axes[1:], (SAMPLE_PERIODS[0], SAMPLE_PERIODS[-1])):
        for m in VARIANTS:
            r = found["nominal", m, Ts][0]
            win = (r["t"] >= t0) & (r["t"] <= t0 + 0.1)
            ax.step(r["t"][win], r["u"][win], where="post", color=colors[m], lw=0.9)
        ax.set_title(f"nominal, Ts = {Ts * 1e3:g} ms: u over 100 ms from t = {t0:g} s",
                     fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("u [N]")
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=3, fontsize=8)
    fig.suptitle("Chattering of ASTDTSMC: explicit (paper) against implicit super-twisting",
                 fontsize=10)

