"""Re-run the paper's simulation study (Section 4) through the two FMUs.

Writes ``indices.csv``, one CSV per run under ``runs/``, the figures of the
paper's Figs 2-5 (nominal) and 6-9 (robust), and ``report.md``.
"""
from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

import numpy as np

from . import paper
from .case import Case
from .master import cosimulate
from . import chattering as chatter
from .results import CHATTERING_COLUMNS, INDEX_COLUMNS, chattering, indices, write_csv

METHODS = ("dsmc", "dtsmc", "adtsmc", "astdtsmc")
SCENARIOS = ("nominal", "robust")
COLUMNS = ("scenario", "method", "Ts") + INDEX_COLUMNS + CHATTERING_COLUMNS
FIGURES = (("pole_angle", "Pole angle x1 [deg]"), ("cart_position", "Cart position x3 [m]"),
           ("sliding_surfaces", "Sliding surfaces"), ("control_input", "Control input u [N]"))
PAPER_FIGS = {"nominal": (2, 3, 4, 5), "robust": (6, 7, 8, 9)}


def run_study(out: Path, stop_time: float = 10.0, controller_fmu="dist/CartPoleController.fmu",
              plant_fmu="dist/CartPolePlant.fmu", progress=True) -> dict:
    """Run every method on both paper scenarios; returns ``{(scenario, method): result}``.

    ``progress``: True prints a line per run to stderr; a file prints there; False is quiet.
    """
    if progress is True:
        progress = sys.stderr
    out.mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    results = {}
    cases = [(sc, m) for sc in SCENARIOS for m in METHODS]
    for i, (sc, m) in enumerate(cases, 1):
        t0 = time.perf_counter()
        res = cosimulate(Case(m, sc, stop_time=stop_time), controller_fmu, plant_fmu)
        write_csv(res, out / "runs" / f"{sc}_{m}.csv")
        results[sc, m] = res
        if progress:
            print(f"[{i}/{len(cases)}] {sc:8s} {m:9s} {time.perf_counter() - t0:5.2f} s",
                  file=progress, flush=True)
    return results


def write_indices(results: dict, path: Path, extra=()) -> list[dict]:
    """``indices.csv``: the study's rows (``Ts`` = 1 ms), then the ``extra`` rows."""
    rows = []
    for (sc, m), res in results.items():
        rows.append({"scenario": sc, "method": m, "Ts": float(res["t"][1] - res["t"][0]),
                     **indices(res), **chattering(res)})
    seen = {(r["scenario"], r["method"], r["Ts"]) for r in rows}
    rows += [r for r in extra if (r["scenario"], r["method"], r["Ts"]) not in seen]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return rows


def plot_figures(results: dict, out: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for sc in SCENARIOS:
        for (name, ylabel), fig_no in zip(FIGURES, PAPER_FIGS[sc]):
            if name == "sliding_surfaces":
                fig, axes = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
            elif name == "control_input":
                fig, axes = plt.subplots(2, 1, figsize=(7, 5.5))
            else:
                fig, ax = plt.subplots(figsize=(7, 3.6))
                axes = [ax]
            for m in METHODS:
                r = results.get((sc, m))
                if r is None:
                    continue
                if name == "pole_angle":
                    axes[0].plot(r["t"], np.degrees(r["theta"]), label=m.upper())
                elif name == "cart_position":
                    axes[0].plot(r["t"], r["x"], label=m.upper())
                elif name == "sliding_surfaces":
                    axes[0].plot(r["t"], r["S1"], label=m.upper(), lw=0.8)
                    axes[1].plot(r["t"], r["S2"], label=m.upper(), lw=0.8)
                else:
                    axes[0].plot(r["t"], r["u"], label=m.upper(), lw=0.6)
                    # A 50 ms window late in the run shows the sampled limit cycle.
                    t_zoom = 0.6 * r["t"][-1]
                    win = (r["t"] >= t_zoom) & (r["t"] <= t_zoom + 0.05)
                    axes[1].step(r["t"][win], r["u"][win], where="post", lw=0.8,
                                 label=m.upper())
            if name == "sliding_surfaces":
                axes[0].set_ylabel("S1 [rad/s]")
                axes[1].set_ylabel("S2 [m/s]")
            else:
                axes[0].set_ylabel(ylabel)
            if name == "control_input":
                # The first swing needs tens of newtons; show the rest at a readable scale.
                u_all = np.concatenate([results[sc, m]["u"] for m in METHODS
                                        if (sc, m) in results])
                lo, hi = np.percentile(u_all, [0.5, 99.5])
                pad = 0.1 * (hi - lo)
                axes[0].set_ylim(lo - pad, hi + pad)
                axes[1].set_ylabel("u [N], 50 ms zoom")
            for ax in axes[1:] if name == "control_input" else axes[-1:]:
                ax.set_xlabel("t [s]")
            axes[0].set_title(f"{sc}: {ylabel.split(' [')[0].lower()} (paper Fig. {fig_no})")
            for ax in axes:
                ax.grid(True, alpha=0.3)
            axes[0].legend(loc="best", fontsize=8)
            fig.tight_layout()
            path = out / f"{sc}_{name}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            paths.append(path)
    return paths


def _rel(ours, theirs):
    return f"{(ours - theirs) / theirs * 100:+.0f}%"


def _settled(res, field, last=2.0):
    tail = res["t"] >= res["t"][-1] - last
    return float(np.mean(res[field][tail]))


DIAGNOSTIC_SHORT_HORIZON = 3.0


def run_diagnostic(stop_time: float) -> dict:
    """READING.md's unphysical diagnostic: the nominal study with ``b2 u`` removed, in-process.

    Returns ``{method: {"short": indices over the first 3 s, "full": over the run,
    "x3_end": final cart position}}``.
    """
    from .inprocess import simulate_inprocess

    out = {}
    for m in METHODS:
        r = simulate_inprocess(Case(m, "nominal", stop_time=stop_time), cart_driven=False)
        short = r[r["t"] <= min(DIAGNOSTIC_SHORT_HORIZON, stop_time) + 1e-9]
        out[m] = {"short": indices(short), "full": indices(r), "x3_end": float(r["x"][-1])}
    return out


def write_report(results: dict, rows: list[dict], out: Path, stop_time: float,
                 diagnostic: dict | None = None, chatter_runs: dict | None = None) -> Path:
    by = {(r["scenario"], r["method"]): r for r in rows if (r["scenario"], r["method"]) in
          results}
    L = []
    L.append("# The paper's simulation study, re-run through the two FMUs\n")
    L.append(f"All runs: `dist/CartPoleController.fmu` and `dist/CartPolePlant.fmu` co-simulated "
             f"by the project's fmpy master, communication step 1 ms, plant RK4 with 4 substeps, "
             f"horizon {stop_time:g} s, the paper presets of `shared/paper/READING.md`. x1 indices "
             f"in degrees, x3 in metres, trapezoidal rule. Every number below is measured by "
             f"this run; the paper's are quoted from its Table 2.\n")
    if "nominal" in {sc for sc, _ in by}:
        L.append("## Table 2 (nominal scenario): ours beside the paper's\n")
        L.append("| method | IAE x1 ours | paper | diff | IAE x3 ours | paper | diff | "
                 "ITAE x1 ours | paper | diff | ITAE x3 ours | paper | diff |")
        L.append("|---|" + "---:|" * 12)
        for m in METHODS:
            r = by.get(("nominal", m))
            if r is None:
                continue
            p = paper.TABLE2[m]
            cells = []
            for k in ("iae_x1", "iae_x3", "itae_x1", "itae_x3"):
                cells += [f"{r[k]:.4f}", f"{p[k]:.4f}", _rel(r[k], p[k])]
            L.append(f"| {m.upper()} | " + " | ".join(cells) + " |")
        L.append("")
        rank = lambda key, src: " < ".join(m.upper() for m in sorted(METHODS, key=src(key)))
        for key in ("iae_x1", "iae_x3", "itae_x1", "itae_x3"):
            ours = rank(key, lambda k: (lambda m: by[("nominal", m)][k]))
            theirs = rank(key, lambda k: (lambda m: paper.TABLE2[m][k]))
            L.append(f"- ranking by {key}: ours {ours}; paper {theirs}")
        L.append("")
    L.append("## All indices\n")
    L.append("| scenario | method | " + " | ".join(INDEX_COLUMNS) +
             " | x1 settled [deg] | x3 settled [m] |")
    L.append("|---|---|" + "---:|" * (len(INDEX_COLUMNS) + 2))
    for (sc, m), r in by.items():
        res = results[sc, m]
        L.append(f"| {sc} | {m} | " + " | ".join(f"{r[k]:.4g}" for k in INDEX_COLUMNS) +
                 f" | {np.degrees(_settled(res, 'theta')):.3f} | {_settled(res, 'x'):.3f} |")
    L.append("\n(settled: mean over the last 2 s)\n")

    L.append("## Where and why the paper's numbers differ\n")
    nominal = [by[("nominal", m)] for m in METHODS if ("nominal", m) in by]
    if nominal:
        x3_ratio = [r["iae_x3"] / paper.TABLE2[r["method"]]["iae_x3"] for r in nominal]
        x1_ratio = [r["iae_x1"] / paper.TABLE2[r["method"]]["iae_x1"] for r in nominal]
        peaks = [r["x3_peak"] for r in nominal]
        L.append(f"- **The printed Table 2 is not reproduced.** Our IAE of x3 is "
                 f"{min(x3_ratio):.0f} to {max(x3_ratio):.0f} times the printed one, our IAE of "
                 f"x1 {min(x1_ratio):.1f} to {max(x1_ratio):.1f} times. READING.md explains why "
                 f"no choice of the missing constants can match it: swinging the pole up from "
                 f"-60 degrees within a fraction of a second forces the cart to move several "
                 f"metres (here x3 peaks at {min(peaks):.1f} to {max(peaks):.1f} m; see "
                 f"`nominal_cart_position.png`), so the x3 indices come out one to three orders "
                 f"of magnitude above the printed ones. Table 2's x3 values describe a cart "
                 f"that hardly moves; under eq. (29) the one force that rights the pole also "
                 f"drives the cart. We do not bend the model to match the table.")
        L.append("- **The ranking differs**: see the rankings above; the paper has ASTDTSMC "
                 "best on every index.")
    for m, printed in paper.BETA_HAT_END.items():
        r = by.get(("nominal", m))
        if r is not None:
            L.append(f"- **Adaptive gain of {m.upper()}** at {stop_time:g} s: "
                     f"{r['beta_hat_end']:.4f} (paper: {printed}).")
    if ("nominal", "astdtsmc") in by:
        tv = {m: by[("nominal", m)]["u_total_variation"] for m in METHODS
              if ("nominal", m) in by}
        smooth = min((v, m) for m, v in tv.items() if m != "astdtsmc")
        L.append(f"- **Chattering**: sampled at 1 ms, the super-twisting law is not "
                 f"chattering-free. The total variation of u over the run is "
                 f"{tv['astdtsmc']:.0f} N for ASTDTSMC against {smooth[0]:.0f} N for "
                 f"{smooth[1].upper()}, the smoothest boundary-layer law: the explicit "
                 f"discretization of the super-twisting term leaves a limit cycle in u (see "
                 f"`nominal_control_input.png`).")
    settled = [(sc, m, np.degrees(_settled(results[sc, m], "theta")), _settled(results[sc, m], "x"))
               for sc, m in results]
    if settled:
        worst = max(settled, key=lambda s: abs(s[3]))
        L.append(f"- **No convergence to the origin** (erratum E8): with the unmatched "
                 f"perturbations `df2 = a sin(x3)` and `d2`, the origin is not an equilibrium. "
                 f"Over the last 2 s of the runs, x3 averages up to {worst[3]:.2f} m "
                 f"({worst[0]}, {worst[1].upper()}) with x1 near {worst[2]:.2f} degrees "
                 f"(table above, columns 'settled').")
    if diagnostic:
        short = min(DIAGNOSTIC_SHORT_HORIZON, stop_time)
        L.append("")
        L.append("### Diagnostic, unphysical: the cart equation without `b2 u`\n")
        L.append("READING.md notes that removing the force from the cart equation reaches the "
                 "printed order of magnitude, but that plant is not a cart pole: the force no "
                 "longer moves the cart, which then drifts away under the unmatched "
                 "perturbation. Measured here in-process (same laws, presets and nominal "
                 "scenario), only to locate the gap; it is never a default. Table 2 does not "
                 f"state its horizon (E5), so the indices are given over the first {short:g} s "
                 f"and over {stop_time:g} s:\n")
        L.append(f"| method | IAE x1 {short:g} s | IAE x3 {short:g} s | ITAE x1 {short:g} s | "
                 f"ITAE x3 {short:g} s | IAE x1 {stop_time:g} s | IAE x3 {stop_time:g} s | "
                 f"x3 at {stop_time:g} s [m] | paper IAE x1 / x3 |")
        L.append("|---|" + "---:|" * 8)
        for m, d in diagnostic.items():
            p, a, b = paper.TABLE2[m], d["short"], d["full"]
            L.append(f"| {m.upper()} | {a['iae_x1']:.3f} | {a['iae_x3']:.4f} | "
                     f"{a['itae_x1']:.3f} | {a['itae_x3']:.4f} | {b['iae_x1']:.2f} | "
                     f"{b['iae_x3']:.2f} | {d['x3_end']:.2f} | "
                     f"{p['iae_x1']:.4f} / {p['iae_x3']:.4f} |")
        L.append("")
        L.append(f"Over the first {short:g} s this unphysical plant gives indices of the printed "
                 "order; over the whole run its undriven cart drifts metres away. Neither "
                 "reading matches the printed table entry for entry.")
    if chatter_runs:
        L.append("")
        boundary = [(m, by["nominal", m]["u_tv_per_s"], by["nominal", m]["u_rms_above_50hz"],
                     by["nominal", m]["s1_band"]) for m in ("dsmc", "dtsmc", "adtsmc")
                    if ("nominal", m) in by]
        L += chatter.report_lines(chatter_runs, rows, min(boundary, key=lambda b: b[1]))
    L.append("")
    L.append("## Figures\n")
    for sc in SCENARIOS:
        for (name, _), fig_no in zip(FIGURES, PAPER_FIGS[sc]):
            if (out / f"{sc}_{name}.png").exists():
                L.append(f"- paper Fig. {fig_no}: ![{sc} {name}]({sc}_{name}.png)")
    L.append("")
    path = out / "report.md"
    path.write_text("\n".join(L))
    return path


def reproduce(out="results", stop_time: float = 10.0, controller_fmu="dist/CartPoleController.fmu",
              plant_fmu="dist/CartPolePlant.fmu", progress=True) -> Path:
    """Run the study and write every output into ``out``; returns the report's path."""
    out = Path(out)
    results = run_study(out, stop_time, controller_fmu, plant_fmu, progress)
    chatter_runs = chatter.run_chattering(
        out, stop_time, controller_fmu, plant_fmu, sys.stderr if progress is True else progress,
        reuse={(sc, m): r for (sc, m), r in results.items() if m == "astdtsmc"})
    rows = write_indices(results, out / "indices.csv", chatter.rows(chatter_runs))
    plot_figures(results, out)
    chatter.plot(chatter_runs, rows, out)
    return write_report(results, rows, out, stop_time, run_diagnostic(stop_time), chatter_runs)
