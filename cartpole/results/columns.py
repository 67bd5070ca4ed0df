"""The columns and units of every CSV the project writes, in one place.

The CSV headers carry bare column names, so that ``numpy.genfromtxt(names=True)``,
``csv.DictReader``, pandas and :func:`cartpole.results.records.read_csv` read them as they
are; the units travel beside them:

- in ``docs/data.md``, rendered from this module (``python -m cartpole.results.columns``;
  a test keeps the two equal);
- in a W3C CSV-on-the-Web metadata file ``csv-metadata.json`` in each folder
  ``cartpole reproduce`` writes (:func:`write_metadata`), which CSVW tools find
  by themselves: each column's ``name``, ``dc:description`` and, where it has
  one, its unit as ``schema:unitText``.

The column lists themselves are the writers' own: ``results.FIELDS`` (with
``results.UNITS``; both, and the signals' meanings, from :mod:`plant.interface`), ``reproduce.COLUMNS``, ``hil.master.LOG_FIELDS`` and
``sweep.RESULT_FIELDS`` (with ``sweep.AXIS_UNITS``) and ``rig_study.RESULT_FIELDS``. The
other units of the last three are kept here, keyed by name; a test checks that every table here has exactly
the writer's columns.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from cartpole.results.balance import FORCE_CUTOFF_HZ, MA_WINDOW_S, MIN_STRETCH_S, SETTLE_S
from cartpole.results.records import PSD_SEGMENT_S
from plant import interface

__all__ = ["Column", "Table", "tables", "markdown", "document", "csvw_table",
           "write_metadata", "write_file_metadata"]


@dataclass(frozen=True)
class Column:
    """One CSV column: its header name, unit ("" for text, flags, booleans) and meaning."""

    name: str
    unit: str
    description: str


@dataclass(frozen=True)
class Table:
    """One kind of CSV file: who writes it, where, and its columns in file order."""

    key: str
    title: str
    written_by: str
    columns: tuple
    notes: str = ""


# A run's columns are the FMUs' output signals (their meanings: plant.interface) and t;
# what a run adds to a signal's meaning, and the columns that say more than the signal.
_RUN_NOTES = {"theta": " (x1)", "omega": " (x2)", "x": " (x3)", "v": " (x4)",
              "beta_hat": "; 0 otherwise", "w": "; 0 otherwise"}
_RUN_OWN = {
    "t": "time of the row; row k holds the plant at t_k and the controller's sample at t_k",
    "u": "force on the cart, held over [t_k, t_k+1); the last row repeats the last force",
}


def _unit(name: str) -> str:
    """A plant signal's unit, as the interface declares it."""
    return interface.variable(interface.PLANT, name).unit


def _meaning(name: str) -> str:
    return interface.variable(interface.PLANT, name).description


def _run_description(name: str) -> str:
    if name in _RUN_OWN:
        return _RUN_OWN[name]
    fmu = interface.PLANT if name in interface.names(interface.PLANT, "output") else \
        interface.CONTROLLER
    return interface.variable(fmu, name).description + _RUN_NOTES.get(name, "")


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

_HIL_LOG = {
    "k": ("1", "period index"),
    "t": ("s", "the period's deadline on the loop's clock"),
    "t_sample": ("s", "the rig's sampling instant"),
    "lateness_us": ("us", "how late the period started after its deadline"),
    "read_us": ("us", "time to read the rig"),
    "compute_us": ("us", "time to compute the force (FMU step or swing-up law)"),
    "write_us": ("us", "time to write the force"),
    "mode": ("", "swingup or balance (the FMU's law)"),
    # the state and the force: their units from the interface, what the log adds to them
    **{name: (_unit(name), f"estimated {_meaning(name)}{note}") for name, note in (
        ("theta", ""), ("omega", " (filtered difference)"), ("x", ""),
        ("v", " (filtered difference)"))},
    "u": (_unit("u"), "force asked by the law"),
    "u_applied": (_unit("u"), "force applied after the DAC's quantization and saturation"),
    "pole_counts": ("1", "pole encoder counts"),
    "cart_counts": ("1", "cart encoder counts"),
    "flags": ("", "bits: 1 left limit, 2 right limit, 4 e-stop, 8 armed"),
}

_SWEEP = {
    "run": ("1", "run number within the study"),
    "method": ("", "control law"),
    "theta0_deg": "initial pole angle",
    "m_p_err_pct": "pole mass of the plant above the controller's model",
    "m_c_err_pct": "cart mass of the plant above the controller's model",
    "L_err_pct": "pole half length of the plant above the controller's model",
    "dist_amp": "amplitude of the disturbances d1 [rad/s2] and d2 [m/s2]",
    "dist_freq": "angular frequency of the disturbances, sin(dist_freq t)",
    "ok": ("", "True when the run finished (no invalid parameter, FMU error, non-finite "
               "result, or a run that killed its worker every time it was tried)"),
    "balanced": ("", "True when the run finished and |theta| and |x| stayed within the "
                     "study's limits over its last settle_s seconds (table.md says which)"),
    "iae_x1": ("deg s", "integral of |x1| over the run, x1 in degrees"),
    "iae_x3": ("m s", "integral of |x3| over the run"),
    "max_abs_theta_deg": ("deg", "largest |theta| over the run"),
    "max_abs_x_m": ("m", "largest |x| over the run"),
    "final_theta_deg": ("deg", "theta at the end of the run"),
    "final_x_m": ("m", "x at the end of the run"),
    "reason": ("", "why a run failed (empty when ok); \"the worker running it died N "
                   "times: ...\" for a run that killed its worker each of the N times it "
                   "was tried"),
}

# The rig study's force figures: over the balanced stretch (cartpole.results.balance), which
# the table's notes define.
_STRETCH = "over the balanced stretch"

_RIG_STUDY = {
    "run": ("1", "run number within the study"),
    "preset": ("", "the rig experiment: catch or swingup (cartpole.hil.presets)"),
    "method": ("", "control law"),
    "gains": ("", "the gains it ran over the method's paper preset and the rig's model, as JSON; "
                  "{} for the method's rig gains (cartpole.hil.presets.RIG_METHOD_GAINS), a "
                  "candidate's in a tuning study; its key swingup: the swing-up settings it ran "
                  "over the preset's (cartpole rig-tune --stage pump)"),
    "estimator": ("", "where the laws' velocities came from (controller.estimators)"),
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
    "stop_reason": ("", "why the run ended (the HIL summary's), or why it failed"),
}


def _limit_cycle_columns() -> dict:
    """The limit-cycle study's columns: the rig study's where they mean the same."""
    from cartpole.studies import limit_cycle as lc

    own = {
        "factor": ("", "the factor switched from the baseline (baseline: none; "
                       "cartpole.studies.limit_cycle.FACTORS)"),
        "level": ("", "its level (preset on the baseline row)"),
        "encoder_scale": ("1", "the encoders' resolution over the calibrated one's: 10 is 10x "
                               "finer (the sim rig and the master both)"),
        "estimator": ("", "where the laws' velocities came from: kalman or difference "
                          "(40 Hz) (controller.estimators)"),
        "kalman_noise_counts": ("1", "the encoder noise the Kalman filter was designed for "
                                     "(the rig's own noise is 0)"),
        "rate_hz": ("Hz", "loop rate"),
        "extra_delay_samples": ("1", "actuator delay beyond the DAQ's one sample, in samples"),
        "coulomb_scale": ("1", "the cart's Coulomb friction over the calibrated 0.4 N (the "
                               "physics only; the master knows the calibrated rig)"),
        "discretization": ("1", "the FMU's discretization code: 1 explicit, 2 implicit "
                                "super-twisting (ASTDTSMC)"),
        "design": ("", "preset: the catch preset's gains as they are; paper: the same with "
                       "zdot_cutoff = 0 and phi_st = 0, the paper's law"),
        "predicted_hz": ("Hz", "the linearized loop's force PSD peak above "
                               f"{FORCE_CUTOFF_HZ:g} Hz, the quantizers as white noise "
                               "(empty when unstable or not predicted)"),
        "predicted_rms_n": ("N", f"the linearized loop's force RMS above {FORCE_CUTOFF_HZ:g} "
                                 "Hz, the quantizers as white noise (empty when unstable or "
                                 "not predicted)"),
        "mode_hz": ("Hz", "frequency of the linearized closed loop's least damped oscillatory "
                          f"pole above {FORCE_CUTOFF_HZ:g} Hz"),
        "mode_abs_z": ("1", "its abs(z): above 1 the linear loop oscillates by itself"),
        "prediction": ("", "why the prediction does not apply, or what it leaves out (empty: "
                           "it applies as it stands)"),
    }
    return {n: own.get(n) or _RIG_STUDY[n] for n in lc.RESULT_FIELDS}


def tables() -> dict:
    """Every CSV the project writes, ``{key: Table}``, built from the writers' column lists."""
    from cartpole.hil.master import LOG_FIELDS
    from cartpole.studies.reproduce import COLUMNS
    from cartpole.results.records import (CHATTERING_COLUMNS, CHATTERING_UNITS, FIELDS, INDEX_COLUMNS,
                          INDEX_UNITS, UNITS)
    from cartpole.studies.sweep import AXIS_UNITS, RESULT_FIELDS
    from cartpole.studies import limit_cycle as lc, rig_study
    import controller

    cols = _limit_cycle_columns()
    index_units = {"scenario": "", "method": "", "Ts": "s",
                   **dict(zip(INDEX_COLUMNS + CHATTERING_COLUMNS, INDEX_UNITS + CHATTERING_UNITS))}
    return {
        "run": Table(
            "run", "One closed-loop run",
            "`cartpole simulate --out FILE`; `cartpole reproduce`: `results/runs/SCENARIO_METHOD"
            ".csv` and `results/runs/SCENARIO_METHOD_TSms.csv`",
            tuple(Column(n, u, _run_description(n)) for n, u in zip(FIELDS, UNITS))),
        "indices": Table(
            "indices", "Indices of the study",
            "`cartpole reproduce`: `results/indices.csv`, one row per scenario, method and Ts",
            tuple(Column(n, index_units[n], _INDEX[n]) for n in COLUMNS)),
        "hil_log": Table(
            "hil_log", "HIL log, one row per control period",
            "`cartpole hil --log FILE`; `cartpole reproduce`: `results/runs/rig-catch_METHOD_"
            "TSms.csv`",
            tuple(Column(n, *_HIL_LOG[n]) for n in LOG_FIELDS),
            "The last line is `#,stop: REASON`: read with `comment=\"#\"` (pandas) or "
            "`comments=\"#\"` (numpy, the default); `csv.DictReader` returns it as a row whose "
            "`k` is `#`."),
        "sweep": Table(
            "sweep", "Robustness study, one row per run",
            "`cartpole sweep --out DIR`: `DIR/results.csv`, in the order the runs finish",
            tuple(Column(n, AXIS_UNITS[n], _SWEEP[n]) if n in AXIS_UNITS
                  else Column(n, *_SWEEP[n]) for n in RESULT_FIELDS),
            "The axis values are what the FMUs ran, checked against their read-back "
            "parameters. A run whose result was lost (cancelled, its worker gone) more often "
            "than `cartpole.studies.sweep.RETRIES` allows has no row until `--resume` runs it."),
        "rig_study": Table(
            "rig_study", "Rig study, one row per run",
            "`cartpole rig-study --out DIR`: `DIR/results.csv`, in the order the runs finish",
            tuple(Column(n, *_RIG_STUDY[n]) for n in rig_study.RESULT_FIELDS),
            f"The balanced stretch starts {SETTLE_S:g} s after the FMU took over (the catch "
            "or the swing-up's handover) and runs to the end of the run; its figures are empty "
            f"(NaN) when it is shorter than {MIN_STRETCH_S:g} s. Balancing figures are empty "
            "for a run that never balanced; a run that failed has every figure empty and its "
            "reason in `stop_reason`."),
        "limit_cycle": Table(
            "limit_cycle", "Limit-cycle study, one row per run",
            "`cartpole limit-cycle --out DIR`: `DIR/results.csv`, in the order the runs finish",
            tuple(Column(n, *cols[n]) for n in cols),
            f"Each method's catch preset on the calibrated sim rig, one factor switched at a "
            f"time from the baseline. The balanced stretch starts {SETTLE_S:g} s after the "
            "catch, as in the rig study. The predicted columns are the linearized sampled "
            "loop's (cartpole.studies.limit_cycle.predict), not the run's."),
        "force_psd": Table(
            "force_psd", "Force PSD of each method's baseline (the limit-cycle study's figure)",
            "`cartpole limit-cycle --out DIR`: `DIR/force_psd.csv`, the data "
            "`DIR/force_psd.png` draws",
            (Column("freq_hz", "Hz", "frequency of the bin"),
             *(Column(f"psd_{m}", "N^2/Hz", f"one-sided Welch PSD ({PSD_SEGMENT_S:g} s Hann "
                      f"segments) of {m}'s applied force over its balanced stretch; nan when "
                      "the study did not run it or it never balanced")
               for m in controller.METHODS)),
            f"Bins from 0 to {lc.PSD_MAX_HZ:g} Hz."),
    }


def markdown(table: Table) -> str:
    """The table's section of ``docs/data.md``."""
    lines = [f"### {table.title} (`{table.key}`)", "", f"Written by {table.written_by}.", "",
             "| column | unit | meaning |", "|---|---|---|"]
    lines += [f"| `{c.name}` | {c.unit or '-'} | {c.description} |" for c in table.columns]
    if table.notes:
        lines += ["", table.notes]
    return "\n".join(lines) + "\n"


def document() -> str:
    """Every table's section, in the order of :func:`tables`."""
    return "\n".join(markdown(t) for t in tables().values())


def csvw_table(url: str, table: Table) -> dict:
    """A CSVW table description of the file ``url`` (relative to the metadata file)."""
    columns = []
    for c in table.columns:
        col = {"name": c.name, "titles": c.name, "dc:description": c.description}
        if c.unit:
            col["schema:unitText"] = c.unit
        columns.append(col)
    out = {"url": url, "dc:title": table.title, "tableSchema": {"columns": columns}}
    if table.notes:
        out["notes"] = [table.notes]
    return out


def write_file_metadata(path, key: str, notes: dict | None = None) -> Path:
    """Write ``PATH-metadata.json`` (CSVW's metadata of one file) for the CSV ``path``.

    ``notes``: what else the file's reader should know, e.g. the parameters that ran.
    """
    path = Path(path)
    table = csvw_table(path.name, tables()[key])
    if notes:
        table.setdefault("notes", []).append(notes)
    doc = {"@context": "http://www.w3.org/ns/csvw", **table}
    out = path.with_name(path.name + "-metadata.json")
    out.write_text(json.dumps(doc, indent=1) + "\n")
    return out


def write_metadata(folder, files: dict) -> Path:
    """Write ``folder/csv-metadata.json`` describing ``files`` (``{file name: table key}``)."""
    folder = Path(folder)
    known = tables()
    doc = {"@context": "http://www.w3.org/ns/csvw",
           "dc:description": "Columns and units of the CSV files in this folder; see "
                             "docs/data.md of cartpole-smc.",
           "tables": [csvw_table(name, known[key]) for name, key in sorted(files.items())]}
    path = folder / "csv-metadata.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


if __name__ == "__main__":
    print(document(), end="")
