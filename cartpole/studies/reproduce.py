"""Re-run the paper's simulation study (Section 4) through the two FMUs.

Writes ``indices.csv``, one CSV per run under ``runs/`` (with ``csv-metadata.json``
giving every column's unit), the figures of the paper's Figs 2-5 (nominal) and 6-9
(robust), and ``report.md``. Every number and every claim of the report is computed
from the rows it names (scenario, method and ``Ts``); its section "Summary" is also
written as ``PAGE`` beside it, the docs' results page (docs/results/paper_study.md is
the default run's).
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

import controller

from cartpole.cosim import paths
from cartpole.cosim.case import Case
from cartpole.cosim.master import cosimulate
from cartpole.results.csvio import write_rows
from cartpole.results.outputs import write_text
from cartpole.results.plotting import figure
from cartpole.hil.loop import HIL_LOG
from cartpole.results.columns import RUN, Column, Table, write_metadata
from cartpole.results.records import (CHATTERING_COLUMNS, CHATTERING_UNITS, INDEX_COLUMNS,
                                      INDEX_UNITS, chattering, indices, tail, write_csv)
from cartpole.studies import chattering as chatter
from cartpole.studies.chattering import STUDY_TS, TAIL_S, row_of
from cartpole.studies import paper

__all__ = ["METHODS", "BASELINE", "run_baseline", "SCENARIOS", "COLUMNS", "INDICES", "STUDY_TS", "PAPER_HORIZON", "TAIL_S",
           "run_study", "study_rows", "write_indices", "row_of", "plot_figures",
           "run_diagnostic", "summary_study", "write_report", "reproduce"]

METHODS = controller.PAPER_METHODS          # the paper's four, in its order
# Beside them, never in Table 2: the LQR baseline (method 5, controller.lqr), its preset.
BASELINE = "lqr"
SCENARIOS = ("nominal", "robust")
COLUMNS = ("scenario", "method", "Ts") + INDEX_COLUMNS + CHATTERING_COLUMNS
_INDEX = {
    "scenario": "nominal, robust (the paper's Section 4) or rig-catch (HIL on the sim rig)",
    "method": "dsmc, dtsmc, adtsmc, astdtsmc, or astdtsmc-implicit (discretization = 2)",
    "Ts": "controller sample period (and communication step)",
    "iae_x1": "integral of |x1| over the run, x1 in degrees, trapezoidal rule",
    "iae_x3": "integral of |x3| over the run",
    "itae_x1": "integral of t |x1| over the run, x1 in degrees",
    "itae_x3": "integral of t |x3| over the run",
    "beta_hat_end": "adaptive gain at the end of the run (empty/nan on the rig rows)",
    "u_total_variation": "sum of |u_k - u_(k-1)| over the run",
    "x3_peak": "largest |x3| over the run",
    "u_tv_per_s": "total variation of u past the first swing (t >= 1 s), per second",
    "u_rms_above_50hz": "RMS of the held force's content above 50 Hz, past t = 1 s",
    "s1_band": "largest |S1| over the last half of the run",
    "u_reversals": "fraction of consecutive steps of u past t = 1 s that change direction",
    "u_step_p50": "median |u_k - u_(k-1)| past t = 1 s",
}
_INDEX_UNITS = {"scenario": "", "method": "", "Ts": "s",
                **dict(zip(INDEX_COLUMNS + CHATTERING_COLUMNS, INDEX_UNITS + CHATTERING_UNITS))}
INDICES = Table("indices", "Indices of the study",
                "`cartpole reproduce`: `results/indices.csv`, one row per scenario, method and Ts",
                tuple(Column(n, _INDEX_UNITS[n], _INDEX[n]) for n in COLUMNS))
FIGURES = (("pole_angle", "pole angle x1", "x1 [deg]"),
           ("cart_position", "cart position x3", "x3 [m]"),
           ("sliding_surfaces", "sliding surfaces", None),
           ("control_input", "control input u", "u [N]"))
PAPER_FIGS = {"nominal": (2, 3, 4, 5), "robust": (6, 7, 8, 9)}
# The docs' results page is the default run of `cartpole reproduce`.
DOCS_HORIZON = {f.name: f.default for f in dataclasses.fields(Case)}["stop_time"]
PAGE = "paper_study.md"      # the Summary as a page of its own, beside report.md
INDEX_LABELS = {"iae_x1": "IAE x1", "iae_x3": "IAE x3", "itae_x1": "ITAE x1",
                "itae_x3": "ITAE x3"}
# The horizon the project reads for Table 2 (the paper prints none: erratum E5).
PAPER_HORIZON = 10.0
READING = "docs/reading.md"  # the project's reading of the paper, relative to the repo


def run_study(out: Path, stop_time: float = 10.0, controller_fmu=paths.CONTROLLER_FMU,
              plant_fmu=paths.PLANT_FMU, progress=True) -> dict:
    """Run every method on both paper scenarios at ``STUDY_TS``.

    Returns ``{(scenario, method): result}``. ``progress``: True prints a line per run to
    stderr; a file prints there; False is quiet.
    """
    cases = [(sc, m) for sc in SCENARIOS for m in METHODS]
    return _run_cases(out, cases, stop_time, controller_fmu, plant_fmu, progress,
                      lambda i: f"[{i}/{len(cases)}]")


def run_baseline(out: Path, stop_time: float = 10.0, controller_fmu=paths.CONTROLLER_FMU,
                 plant_fmu=paths.PLANT_FMU, progress=True) -> dict:
    """The LQR baseline (its preset) on both paper scenarios at ``STUDY_TS``, into
    ``out/runs/<scenario>_lqr.csv``; returns ``{(scenario, 'lqr'): result}``."""
    return _run_cases(out, [(sc, BASELINE) for sc in SCENARIOS], stop_time, controller_fmu,
                      plant_fmu, progress, lambda i: "[baseline]")


def _run_cases(out: Path, cases, stop_time, controller_fmu, plant_fmu, progress, tag) -> dict:
    """Each ``(scenario, method)`` of ``cases`` through the FMUs into ``out/runs/``, a line
    per run on ``progress`` (True: stderr) headed by ``tag(i)``."""
    if progress is True:
        progress = sys.stderr
    (out / "runs").mkdir(parents=True, exist_ok=True)
    results = {}
    for i, (sc, m) in enumerate(cases, 1):
        t0 = time.perf_counter()
        res = cosimulate(Case(m, sc, stop_time=stop_time, step=STUDY_TS), controller_fmu,
                         plant_fmu)
        write_csv(res, out / "runs" / f"{sc}_{m}.csv")
        results[sc, m] = res
        if progress:
            print(f"{tag(i)} {sc:8s} {m:9s} {time.perf_counter() - t0:5.2f} s",
                  file=progress, flush=True)
    return results


def _report_baseline(baseline: dict, rows: list[dict]) -> list[str]:
    """The LQR rows beside the paper's four: never part of Table 2."""
    scales = controller.preset(BASELINE)
    L = ["## Baseline beside the paper: LQR (not in Table 2)\n",
         "Discrete LQR on eq. (29) linearized at upright (`controller.lqr`, method 5), "
         "Bryson scales " + ", ".join(f"`{n}` = {getattr(scales, n):g}" for n in
                                      ("q_theta", "q_omega", "q_x", "q_v", "r_u"))
         + " (its preset), the same FMUs, scenarios "
         "and sample period. Rows `lqr` of `indices.csv`.\n",
         "| scenario | IAE x1 [deg s] | IAE x3 [m s] | ITAE x1 [deg s^2] | ITAE x3 [m s^2] | "
         "TV of u [N] | max \\|x3\\| [m] | x1 mean, last "
         f"{TAIL_S:g} s [deg] |",
         "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for sc, m in baseline:
        r, tl = row_of(rows, sc, m), tail(baseline[sc, m], TAIL_S)
        L.append(f"| {sc} | {r['iae_x1']:.4g} | {r['iae_x3']:.4g} | {r['itae_x1']:.4g} | "
                 f"{r['itae_x3']:.4g} | {r['u_total_variation']:.4g} | {r['x3_peak']:.3g} | "
                 f"{tl['theta_mean_deg']:.3f} |")
    L.append("")
    return L


def study_rows(results: dict) -> list[dict]:
    """The rows of the main study: ``Ts = STUDY_TS``, indices and chattering measures."""
    return [{"scenario": sc, "method": m, "Ts": STUDY_TS, **indices(res), **chattering(res)}
            for (sc, m), res in results.items()]


def write_indices(results: dict, path: Path, extra=()) -> list[dict]:
    """``indices.csv``: the study's rows (``Ts = STUDY_TS``), then the ``extra`` rows
    that are not already among them; returns the rows written."""
    rows = study_rows(results)
    seen = {(r["scenario"], r["method"], r["Ts"]) for r in rows}
    rows += [r for r in extra if (r["scenario"], r["method"], r["Ts"]) not in seen]
    write_rows(path, COLUMNS, rows)
    return rows


def _has(rows, scenario, method, Ts=STUDY_TS) -> bool:
    try:
        row_of(rows, scenario, method, Ts)
    except KeyError:
        return False
    return True


def _legend_outside(fig, axes):
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=8)


def _plot_state(axes, runs, name, title, ylabel) -> None:
    """Pole angle or cart position of every run, one panel."""
    ax = axes[0]
    for m, r in runs:
        y = np.degrees(r["theta"]) if name == "pole_angle" else r["x"]
        ax.plot(r["t"], y, label=m.upper())
    ax.set_title(title)
    ax.set_ylabel(ylabel)


def _plot_surfaces(axes, runs, title) -> None:
    """S1 above S2, every run."""
    for m, r in runs:
        axes[0].plot(r["t"], r["S1"], label=m.upper(), lw=0.8)
        axes[1].plot(r["t"], r["S2"], label=m.upper(), lw=0.8)
    axes[0].set_title(f"{title}: pole surface S1")
    axes[0].set_ylabel("S1 [rad/s]")
    axes[1].set_title("cart surface S2")
    axes[1].set_ylabel("S2 [m/s]")


def _plot_control(axes, runs, title, ylabel) -> None:
    """The force over its full range, clipped to 99 % of its samples, and over 50 ms."""
    u_all = np.concatenate([r["u"] for _, r in runs])
    lo, hi = np.percentile(u_all, [0.5, 99.5])
    pad = 0.1 * (hi - lo)
    t_end = runs[0][1]["t"][-1]
    t_zoom = 0.6 * t_end
    for m, r in runs:
        axes[0].plot(r["t"], r["u"], label=m.upper(), lw=0.6)
        axes[1].plot(r["t"], r["u"], label=m.upper(), lw=0.6)
        # A 50 ms window late in the run shows the sampled limit cycle.
        win = (r["t"] >= t_zoom) & (r["t"] <= t_zoom + 0.05)
        axes[2].step(r["t"][win], r["u"][win], where="post", lw=0.8,
                     label=m.upper())
    axes[0].set_title(f"{title}: full range, {u_all.min():.0f} to "
                      f"{u_all.max():.0f} N")
    axes[1].set_ylim(lo - pad, hi + pad)
    axes[1].set_title(f"y axis clipped to {lo - pad:.2f} ... {hi + pad:.2f} N "
                      f"(99 % of the samples); the first swing leaves the axis",
                      fontsize=9)
    axes[2].set_title(f"50 ms from t = {t_zoom:.3g} s: the held force of each "
                      f"sample", fontsize=9)
    for ax in axes:
        ax.set_ylabel(ylabel)


# Each figure's panels: (rows, figure size).
_PANELS = {"pole_angle": (1, (8, 3.8)), "cart_position": (1, (8, 3.8)),
           "sliding_surfaces": (2, (8, 6)), "control_input": (3, (8, 8.5))}


def plot_figures(results: dict, out: Path) -> list[Path]:
    """The paper's Figs 2-9 from ``results``; returns the PNGs' paths.

    Every panel has a title and labelled axes; the legend sits outside the axes. The
    control input is shown over its full range, then at the range that holds 99 % of
    its samples (the clipping is said in that panel's title), then over 50 ms.
    """
    written = []
    for sc in SCENARIOS:
        runs = [(m, results[sc, m]) for m in METHODS if (sc, m) in results]
        if not runs:
            continue
        for (name, what, ylabel), fig_no in zip(FIGURES, PAPER_FIGS[sc]):
            title = f"{sc}: {what} (paper Fig. {fig_no})"
            path = out / f"{sc}_{name}.png"
            n, size = _PANELS[name]
            with figure(path, 110, n, 1, figsize=size, layout="constrained") as (fig, axes):
                axes = [axes] if n == 1 else list(axes)
                if name == "sliding_surfaces":
                    _plot_surfaces(axes, runs, title)
                elif name == "control_input":
                    _plot_control(axes, runs, title, ylabel)
                else:
                    _plot_state(axes, runs, name, title, ylabel)
                for ax in axes:
                    ax.set_xlabel("t [s]")
                    ax.grid(True, alpha=0.3)
                _legend_outside(fig, axes)
            written.append(path)
    return written


DIAGNOSTIC_SHORT_HORIZON = 3.0


def run_diagnostic(stop_time: float) -> dict:
    """The reading's unphysical diagnostic: the nominal study with ``b2 u`` removed, in-process.

    Returns ``{method: {"short": indices over the first 3 s, "full": over the run,
    "x3_end": final cart position}}``.
    """
    from cartpole.cosim.inprocess import simulate_inprocess

    out = {}
    for m in METHODS:
        r = simulate_inprocess(Case(m, "nominal", stop_time=stop_time), cart_driven=False)
        short = r[r["t"] <= min(DIAGNOSTIC_SHORT_HORIZON, stop_time) + 1e-9]
        out[m] = {"short": indices(short), "full": indices(r), "x3_end": float(r["x"][-1])}
    return out


def _rel(ours, theirs):
    return f"{(ours - theirs) / theirs * 100:+.0f}%"


def _span(values, fmt):
    lo, hi = min(values), max(values)
    return f"{lo:{fmt}}" if f"{lo:{fmt}}" == f"{hi:{fmt}}" else f"{lo:{fmt}} to {hi:{fmt}}"


def _ratio_fmt(values) -> str:
    """Whole numbers for large ratios, two significant digits for small ones."""
    return ".0f" if min(values) >= 10 else ".2g"


def _length_fmt(values) -> str:
    return ".1f" if min(values) >= 1 else ".2g"


def _ranking(key, value):
    return sorted(METHODS, key=lambda m: value(m, key))


def _nominal(rows):
    return [m for m in METHODS if _has(rows, "nominal", m)]


def _horizon_note(stop_time):
    if stop_time == PAPER_HORIZON:
        return []
    return [f"**This run's horizon is {stop_time:g} s, not the {PAPER_HORIZON:g} s the project "
            f"reads for Table 2**: its indices integrate over a different span and are not "
            f"comparable with the printed ones; the remarks below say only what this run "
            f"shows.\n"]


def _summary_table(rows, nominal, stop_time) -> list[str]:
    """The results page's table: our nominal indices, the paper's in brackets."""
    ms = f"{STUDY_TS * 1e3:g} ms"
    L = [f"Measured by `cartpole reproduce` ({stop_time:g} s, {ms}, through the FMUs); the "
         f"paper's Table 2 in brackets.\n",
         f"| nominal | IAE x1 [deg s] | IAE x3 [m s] | ITAE x1 [deg s^2] | ITAE x3 [m s^2] | "
         f"beta_hat({stop_time:g} s) | TV of u [N] | max \\|x3\\| [m] |",
         "|---|" + "---:|" * 7]
    for m in nominal:
        r, p = row_of(rows, "nominal", m), paper.TABLE2[m]
        beta = (f"{r['beta_hat_end']:.4g} ({paper.BETA_HAT_END[m]})"
                if m in paper.BETA_HAT_END else "-")
        L.append(f"| {m.upper()} | " + " | ".join(
            f"{r[k]:.4g} ({p[k]:.4g})" for k in ("iae_x1", "iae_x3", "itae_x1", "itae_x3")) +
            f" | {beta} | {r['u_total_variation']:.4g} | {r['x3_peak']:.3g} |")
    L.append("")
    L += _horizon_note(stop_time)
    return L


def _summary_table2(results, rows, nominal, stop_time) -> list[str]:
    """Whether Table 2 is reproduced, how far off and why."""
    L = []
    ratio = {k: [row_of(rows, "nominal", m)[k] / paper.TABLE2[m][k] for m in nominal]
             for k in ("iae_x1", "iae_x3")}
    close = all(abs(row_of(rows, "nominal", m)[k] / paper.TABLE2[m][k] - 1) <= 0.1
                for m in nominal for k in paper.TABLE2[m])
    peaks = [row_of(rows, "nominal", m)["x3_peak"] for m in nominal]
    theta0 = np.degrees(results["nominal", nominal[0]]["theta"][0])
    best = {k: _ranking(k, lambda m, k: row_of(rows, "nominal", m)[k])[0]
            for k in ("iae_x1", "iae_x3", "itae_x1", "itae_x3") if len(nominal) == len(METHODS)}
    paper_best = {k: _ranking(k, lambda m, k: paper.TABLE2[m][k])[0] for k in best}
    x3, x1 = ratio["iae_x3"], ratio["iae_x1"]
    if close:
        L.append("- **Table 2 is reproduced** within 10 % on every index.")
    else:
        if min(x3) > 1:                   # the cart-drive argument explains the excess
            text = (f"- **Table 2 is not reproduced**, and by the project's reading of eq. "
                    f"(29) (`{READING}`) it cannot be: the force that swings the pole up from "
                    f"{theta0:.0f} degrees also drives the cart, here "
                    f"{_span(peaks, _length_fmt(peaks))} m (max |x3|), so the x3 indices are "
                    f"{_span(x3, _ratio_fmt(x3))} times the printed ones (IAE)")
        else:
            text = (f"- **Table 2 is not reproduced** over this {stop_time:g} s run: the x3 "
                    f"indices are {_span(x3, _ratio_fmt(x3))} times the printed ones (IAE), "
                    f"the cart having moved {_span(peaks, _length_fmt(peaks))} m (max |x3|)")
        text += f"; x1 indices are {_span(x1, _ratio_fmt(x1))} times."
        ours, theirs = set(best.values()), set(paper_best.values())
        if best and len(ours) == 1 and len(theirs) == 1 and ours != theirs:
            text += (f" The ranking differs too: {ours.pop().upper()}, not "
                     f"{theirs.pop().upper()}, has the smallest indices.")
        elif best and any(best[k] != paper_best[k] for k in best):
            text += " The ranking differs too: the smallest " + "; ".join(
                f"{INDEX_LABELS[k]} is {best[k].upper()}'s (paper: {paper_best[k].upper()}'s)"
                for k in best if best[k] != paper_best[k]) + "."
        text += " We never bend the model to match the table."
        L.append(text)
    return L


def _summary_diagnostic(diagnostic, stop_time) -> list[str]:
    """What the unphysical diagnostic gives, in one finding."""
    L = []
    short = min(DIAGNOSTIC_SHORT_HORIZON, stop_time)
    a = [diagnostic[m]["short"] for m in METHODS]
    order = [d[k] / paper.TABLE2[m][k] for m, d in zip(METHODS, a)
             for k in ("iae_x1", "iae_x3")]
    printed = all(0.1 <= q <= 10 for q in order)
    drift = [abs(diagnostic[m]["x3_end"]) for m in METHODS]
    L.append(f"  The report's labelled, unphysical diagnostic (the cart equation without "
             f"`b2 u`, in-process) gives indices {'of' if printed else 'not of'} the printed "
             f"order over the first {short:g} s (IAE x1 "
             f"{_span([d['iae_x1'] for d in a], '.0f')}, IAE x3 "
             f"{_span([d['iae_x3'] for d in a], '.2g')}); at {stop_time:g} s its undriven "
             f"cart is {_span(drift, _length_fmt(drift))} m away.")
    return L


def _summary_adaptive_and_chattering(results, rows, nominal, stop_time) -> list[str]:
    """ADTSMC's adaptive gain; whether the super-twisting law chatters when sampled."""
    ms = f"{STUDY_TS * 1e3:g} ms"
    L = []
    if "adtsmc" in nominal:
        import controller

        r = row_of(rows, "nominal", "adtsmc")
        L.append(f"- **ADTSMC's adaptive gain** reaches {r['beta_hat_end']:.4g} at "
                 f"{stop_time:g} s with `kappa1 = {controller.preset('adtsmc').kappa1:g}` "
                 f"(paper: {paper.BETA_HAT_END['adtsmc']}).")
    if "astdtsmc" in nominal and "dsmc" in nominal:
        r, d = row_of(rows, "nominal", "astdtsmc"), row_of(rows, "nominal", "dsmc")
        after = chatter.after(stop_time)
        tv = r["u_total_variation"] / d["u_total_variation"]
        resting = tail(results["nominal", "astdtsmc"], TAIL_S)["at_rest"]
        cycle = r["u_reversals"] >= 0.9 and resting       # a cycle needs a settled state
        if r["u_reversals"] > 0.5:
            L.append(f"- **The super-twisting law chatters when sampled**: at {ms} its explicit "
                     f"discretization makes u change direction at {r['u_reversals']:.0%} of "
                     f"the samples past {after:g} s ("
                     f"{'a limit cycle of two samples, ' if cycle else ''}"
                     f"median step {r['u_step_p50']:.2g} N); its total variation over the run is "
                     f"{tv:.0f} times DSMC's.")
        else:
            L.append(f"- **The super-twisting law does not chatter here**: at {ms} u changes "
                     f"direction at {r['u_reversals']:.0%} of the samples past {after:g} s; "
                     f"its total variation over the run is {tv:.1f} times DSMC's.")
    return L


def _summary_convergence(results) -> list[str]:
    """Where the states settle (or that this run cannot tell)."""
    L = []
    tails = {(sc, m): tail(res, TAIL_S) for (sc, m), res in results.items()}
    moving = [(k, v) for k, v in tails.items() if not v["at_rest"]]
    if not moving:
        L.append(f"- **The states do not converge to the origin**: the unmatched perturbations "
                 f"`df2`, `d2` (erratum E8) leave the runs at rest over their last "
                 f"{TAIL_S:g} s with x3 at {_span([abs(v['x_mean']) for v in tails.values()], '.1f')} m "
                 f"and x1 at {_span([abs(v['theta_mean_deg']) for v in tails.values()], '.1f')} "
                 f"degrees (means; table 'All indices' of the report).")
    else:
        (sc, m), worst = max(moving, key=lambda kv: kv[1]["omega_max_deg"])
        L.append(f"- **Where the states settle cannot be told from this run**: over its last "
                 f"{worst['window']:g} s, {len(moving)} of {len(tails)} runs are still moving "
                 f"(up to {worst['omega_max_deg']:.0f} deg/s, {sc} {m.upper()}).")
    return L


def summary_study(results: dict, rows: list[dict], stop_time: float,
                  diagnostic: dict | None = None) -> list[str]:
    """The results page's study part: the table and its findings, from ``rows``."""
    nominal = _nominal(rows)
    if not nominal:
        return []
    L = _summary_table(rows, nominal, stop_time)
    L += _summary_table2(results, rows, nominal, stop_time)
    if diagnostic:
        L += _summary_diagnostic(diagnostic, stop_time)
    L += _summary_adaptive_and_chattering(results, rows, nominal, stop_time)
    L += _summary_convergence(results)
    L.append("")
    return L


def _report_intro(stop_time) -> list[str]:
    """The report's title and how every run was made."""
    L = ["# The paper's simulation study, re-run through the two FMUs\n",
         f"All runs: `{paths.CONTROLLER_FMU}` and `{paths.PLANT_FMU}` co-simulated by "
         f"the project's fmpy master, communication step {STUDY_TS * 1e3:g} ms (the rows of "
         f"`indices.csv` with `Ts = {STUDY_TS!r}`; the chattering study adds others), plant "
         f"RK4 with 4 substeps, horizon {stop_time:g} s, the paper presets of the project's "
         f"reading of the paper (`{READING}` in the repository). x1 indices in "
         f"degrees, x3 in metres, trapezoidal rule; every column's unit is in "
         f"`csv-metadata.json` and in `docs/data.md` of the repository. Every number below is "
         f"measured by this run; the paper's are quoted from its Table 2.\n"]
    return L


def _report_summary(results, rows, stop_time, diagnostic, chatter_runs) -> list[str]:
    """The section the docs' results page is: :func:`summary_study` and the chattering
    study's."""
    L = []
    summary = summary_study(results, rows, stop_time, diagnostic)
    chat_summary = chatter.summary(chatter_runs, rows) if chatter_runs else []
    if summary or chat_summary:
        L.append("## Summary\n")
        L.append(f"(`{PAGE}` beside this report is this section; the docs' results page is "
                 "that of the default run.)\n" if stop_time == DOCS_HORIZON else
                 f"(The docs' results page is the {DOCS_HORIZON:g} s run; this one lasts "
                 f"{stop_time:g} s.)\n")
        L += summary + chat_summary
    return L


def summary_page(results, rows, stop_time, diagnostic, chatter_runs) -> str:
    """``PAGE``: the report's Summary as a page, naming the command and the machine."""
    from cartpole.results.outputs import machine, page_header

    summary = summary_study(results, rows, stop_time, diagnostic)
    chat_summary = chatter.summary(chatter_runs, rows) if chatter_runs else []
    return "\n".join([
        page_header(f"cartpole reproduce --stop-time {stop_time:g}",
                    f"{PAGE} beside results/report.md"),
        "# The paper's study, re-run through the FMUs\n",
        f"On {machine()}; `results/report.md` has the full comparison, the robust scenario "
        "and the figures.\n",
        *summary, *chat_summary, ""])


def _report_table2(rows, nominal) -> list[str]:
    """Table 2, ours beside the paper's, and the rankings by each index."""
    L = []
    L.append(f"## Table 2 (nominal scenario, Ts = {STUDY_TS * 1e3:g} ms): ours beside the "
             f"paper's\n")
    L.append("| method | IAE x1 ours | paper | diff | IAE x3 ours | paper | diff | "
             "ITAE x1 ours | paper | diff | ITAE x3 ours | paper | diff |")
    L.append("|---|" + "---:|" * 12)
    for m in nominal:
        r, p = row_of(rows, "nominal", m), paper.TABLE2[m]
        cells = []
        for k in ("iae_x1", "iae_x3", "itae_x1", "itae_x3"):
            cells += [f"{r[k]:.4f}", f"{p[k]:.4f}", _rel(r[k], p[k])]
        L.append(f"| {m.upper()} | " + " | ".join(cells) + " |")
    L.append("")
    for key in ("iae_x1", "iae_x3", "itae_x1", "itae_x3"):
        ours = " < ".join(m.upper() for m in sorted(
            nominal, key=lambda m: row_of(rows, "nominal", m)[key]))
        theirs = " < ".join(m.upper() for m in sorted(
            nominal, key=lambda m: paper.TABLE2[m][key]))
        L.append(f"- ranking by {key}: ours {ours}; paper {theirs}"
                 f"{' (the same)' if ours == theirs else ''}")
    L.append("")
    return L


def _report_all_indices(results, rows) -> list[str]:
    """Every run's indices and what its last ``TAIL_S`` seconds show."""
    from cartpole.results.records import REST_OMEGA_DEG_S, REST_V

    L = []
    L.append(f"## All indices (Ts = {STUDY_TS * 1e3:g} ms)\n")
    L.append("| scenario | method | " + " | ".join(INDEX_COLUMNS) +
             f" | x1 mean, last {TAIL_S:g} s [deg] | x3 mean [m] | max \\|omega\\| [deg/s] | "
             f"max \\|v\\| [m/s] | at rest |")
    L.append("|---|---|" + "---:|" * (len(INDEX_COLUMNS) + 4) + "---|")
    for sc, m in results:
        r, tl = row_of(rows, sc, m), tail(results[sc, m], TAIL_S)
        L.append(f"| {sc} | {m} | " + " | ".join(f"{r[k]:.4g}" for k in INDEX_COLUMNS) +
                 f" | {tl['theta_mean_deg']:.3f} | {tl['x_mean']:.3f} | "
                 f"{tl['omega_max_deg']:.3g} | {tl['v_max']:.3g} | "
                 f"{'yes' if tl['at_rest'] else 'no'} |")
    L.append(f"\n(last {TAIL_S:g} s of each run, or the whole run if it is shorter; at rest: "
             f"the window excludes the start and stays within {REST_OMEGA_DEG_S:g} deg/s and "
             f"{REST_V:g} m/s)\n")

    return L


def _report_table2_gap(rows, nominal) -> list[str]:
    """Why our Table 2 differs from the paper's, and how the rankings compare."""
    L = []
    x3_ratio = [row_of(rows, "nominal", m)["iae_x3"] / paper.TABLE2[m]["iae_x3"]
                for m in nominal]
    decades = [math.log10(q) for q in x3_ratio]
    peaks = [row_of(rows, "nominal", m)["x3_peak"] for m in nominal]
    L.append(f"- **Table 2 against this run.** Our IAE of x3 is {_span(x3_ratio, '.0f')} "
             f"times the printed one ({_span(decades, '.1f')} orders of magnitude), while x3 "
             f"peaks at {_span(peaks, '.1f')} m (see `nominal_cart_position.png`). The "
             f"project's reading (`{READING}`) explains why no choice of the "
             f"missing constants can match the table under eq. (29): the one force that "
             f"rights the pole also drives the cart, and Table 2's x3 values describe a "
             f"cart that hardly moves. We do not bend the model to match the table.")
    if len(nominal) == len(METHODS):
        firsts = {k: _ranking(k, lambda m, k: row_of(rows, "nominal", m)[k])[0]
                  for k in ("iae_x1", "iae_x3", "itae_x1", "itae_x3")}
        pfirsts = {k: _ranking(k, lambda m, k: paper.TABLE2[m][k])[0] for k in firsts}
        same = sum(firsts[k] == pfirsts[k] for k in firsts)
        L.append(f"- **Rankings**: the paper has "
                 f"{', '.join(sorted({m.upper() for m in pfirsts.values()}))} best on every "
                 f"index; this run's best agrees on {same} of 4 indices (rankings above).")
    return L


def _report_gains_and_variation(results, rows, nominal, stop_time) -> list[str]:
    """The adaptive gains at the end and the total variation of u."""
    L = []
    for m, printed in paper.BETA_HAT_END.items():
        if m in nominal:
            L.append(f"- **Adaptive gain of {m.upper()}** at {stop_time:g} s: "
                     f"{row_of(rows, 'nominal', m)['beta_hat_end']:.4f} (paper: {printed}).")
    if "astdtsmc" in nominal and len(nominal) > 1:
        tv = {m: row_of(rows, "nominal", m)["u_total_variation"] for m in nominal}
        smooth = min((v, m) for m, v in tv.items() if m != "astdtsmc")
        rev = row_of(rows, "nominal", "astdtsmc")["u_reversals"]
        settled = tail(results["nominal", "astdtsmc"], TAIL_S)["at_rest"]
        L.append(f"- **Total variation of u** over the run: {tv['astdtsmc']:.0f} N for ASTDTSMC "
                 f"against {smooth[0]:.0f} N for {smooth[1].upper()}, the smoothest "
                 f"boundary-layer law. Past t = {chatter.after(stop_time):g} s, ASTDTSMC's force "
                 f"changes direction at {rev:.0%} of the samples"
                 f"{': the explicit super-twisting term leaves a limit cycle in u' if rev > 0.5 and settled else ''}"
                 f" (see `nominal_control_input.png`).")
    return L


def _report_convergence(results) -> list[str]:
    """Whether and where the states come to rest."""
    L = []
    tails = {k: tail(res, TAIL_S) for k, res in results.items()}
    if tails and all(v["at_rest"] for v in tails.values()):
        (sc, m), worst = max(tails.items(), key=lambda kv: abs(kv[1]["x_mean"]))
        L.append(f"- **No convergence to the origin** (erratum E8): with the unmatched "
                 f"perturbations `df2 = a sin(x3)` and `d2`, the origin is not an equilibrium. "
                 f"Every run is at rest over its last {TAIL_S:g} s, off the origin: x3 averages "
                 f"up to {worst['x_mean']:.2f} m ({sc}, {m.upper()}) with x1 near "
                 f"{worst['theta_mean_deg']:.2f} degrees (table above).")
    elif tails:
        still = sum(not v["at_rest"] for v in tails.values())
        L.append(f"- **Convergence**: {still} of {len(tails)} runs are not at rest over their "
                 f"last {min(v['window'] for v in tails.values()):g} s, so this run cannot show "
                 f"where the states settle (table above).")
    return L


def _report_diagnostic(diagnostic, stop_time) -> list[str]:
    """The unphysical diagnostic: the cart equation without ``b2 u``."""
    L = []
    short = min(DIAGNOSTIC_SHORT_HORIZON, stop_time)
    L.append("")
    L.append("### Diagnostic, unphysical: the cart equation without `b2 u`\n")
    L.append("The project's reading notes that removing the force from the cart equation "
             "reaches the printed order of magnitude, but that plant is not a cart pole: the "
             "force no longer moves the cart, which then drifts under the unmatched "
             "perturbation. Measured here in-process (same laws, presets and nominal "
             "scenario), only to locate the gap; it is never a default. Table 2 does not "
             f"state its horizon (E5), so the indices are given over the first {short:g} s"
             + (f" and over {stop_time:g} s" if short < stop_time else "") + ":\n")
    both = short < stop_time          # a run no longer than the short horizon has one
    L.append(f"| method | IAE x1 {short:g} s | IAE x3 {short:g} s | ITAE x1 {short:g} s | "
             f"ITAE x3 {short:g} s | "
             + (f"IAE x1 {stop_time:g} s | IAE x3 {stop_time:g} s | " if both else "")
             + f"x3 at {stop_time:g} s [m] | paper IAE x1 / x3 |")
    L.append("|---|" + "---:|" * (8 if both else 6))
    for m, d in diagnostic.items():
        p, a, b = paper.TABLE2[m], d["short"], d["full"]
        L.append(f"| {m.upper()} | {a['iae_x1']:.3f} | {a['iae_x3']:.4f} | "
                 f"{a['itae_x1']:.3f} | {a['itae_x3']:.4f} | "
                 + (f"{b['iae_x1']:.2f} | {b['iae_x3']:.2f} | " if both else "")
                 + f"{d['x3_end']:.2f} | {p['iae_x1']:.4f} / {p['iae_x3']:.4f} |")
    L.append("")
    drift = [abs(d["x3_end"]) for d in diagnostic.values()]
    L.append(f"At {stop_time:g} s this unphysical plant's undriven cart is "
             f"{_span(drift, _length_fmt(drift))} m from the origin. "
             f"{'Neither horizon matches' if both else 'It does not match'} the printed "
             f"table entry for entry.")
    return L


def _report_figures(out) -> list[str]:
    """Links to the figures written into ``out``."""
    L = []
    for sc in SCENARIOS:
        for (name, _, _), fig_no in zip(FIGURES, PAPER_FIGS[sc]):
            if (out / f"{sc}_{name}.png").exists():
                L.append(f"- paper Fig. {fig_no}: ![{sc} {name}]({sc}_{name}.png)")
    return L


def write_report(results: dict, rows: list[dict], out: Path, stop_time: float,
                 diagnostic: dict | None = None, chatter_runs: dict | None = None,
                 baseline: dict | None = None) -> Path:
    """``report.md`` from the study's results and the rows of ``indices.csv``; ``baseline``
    (:func:`run_baseline`) adds the LQR section after the paper's indices."""
    nominal = _nominal(rows)
    L = _report_intro(stop_time)
    L += _report_summary(results, rows, stop_time, diagnostic, chatter_runs)
    if nominal:
        L += _report_table2(rows, nominal)
    L += _report_all_indices(results, rows)
    if baseline:
        L += _report_baseline(baseline, rows)
    L.append("## Where and why the paper's numbers differ\n")
    if nominal:
        L += _report_table2_gap(rows, nominal)
    L += _report_gains_and_variation(results, rows, nominal, stop_time)
    L += _report_convergence(results)
    if diagnostic:
        L += _report_diagnostic(diagnostic, stop_time)
    if chatter_runs:
        L.append("")
        boundary = [(m, row_of(rows, "nominal", m)) for m in ("dsmc", "dtsmc", "adtsmc")
                    if m in nominal]
        L += chatter.report_lines(chatter_runs, rows, min(boundary,
                                                          key=lambda b: b[1]["u_tv_per_s"]))
    L.append("")
    L.append("## Figures\n")
    L += _report_figures(out)
    L.append("")
    path = out / "report.md"
    write_text(path, "\n".join(L))
    write_text(out / PAGE, summary_page(results, rows, stop_time, diagnostic, chatter_runs))
    return path


def reproduce(out="results", stop_time: float = 10.0, controller_fmu=paths.CONTROLLER_FMU,
              plant_fmu=paths.PLANT_FMU, progress=True) -> Path:
    """Run the study and write every output into ``out``; returns the report's path."""
    out = Path(out)
    results = run_study(out, stop_time, controller_fmu, plant_fmu, progress)
    chatter_runs = chatter.run_chattering(
        out, stop_time, controller_fmu, plant_fmu, sys.stderr if progress is True else progress,
        reuse={(sc, m): r for (sc, m), r in results.items() if m == "astdtsmc"})
    baseline = run_baseline(out, stop_time, controller_fmu, plant_fmu, progress)
    rows = write_indices(results, out / "indices.csv",
                         chatter.rows(chatter_runs) + study_rows(baseline))
    write_metadata(out, {"indices.csv": INDICES})
    names = ([f"{sc}_{m}.csv" for sc, m in {**results, **baseline}]
             + [chatter.run_file(*k) for k in chatter_runs])
    write_metadata(out / "runs", {n: HIL_LOG if n.startswith(chatter.RIG_SCENARIO) else RUN
                                  for n in names if (out / "runs" / n).exists()})
    plot_figures(results, out)
    chatter.plot(chatter_runs, rows, out)
    return write_report(results, rows, out, stop_time, run_diagnostic(stop_time), chatter_runs,
                        baseline)
