"""Closed-loop results: one record layout, CSV and the performance indices.

The column names and units of every CSV the project writes are listed in
:mod:`cartpole.results.columns` and ``docs/data.md``; the units of this module's columns
are defined here (``INDEX_UNITS``, ``CHATTERING_UNITS``) or, for the signals, in
:mod:`plant.interface` (``UNITS``).
"""
from __future__ import annotations

import csv
import math

import numpy as np

from cartpole.errors import InvalidValueError
from cartpole.results.csvio import cells, read_columns, write_rows
from plant import interface

__all__ = ["FIELDS", "UNITS", "RESULT_DTYPE", "CSV_ROW_BYTES", "INDEX_COLUMNS", "INDEX_UNITS",
           "CHATTERING_COLUMNS", "CHATTERING_UNITS", "PSD_SEGMENT_S", "REST_OMEGA_DEG_S", "REST_V",
           "as_result", "write_csv", "write_csv_header", "append_csv_rows", "read_csv",
           "indices", "RunningIndices", "late_start", "total_variation_per_s", "psd", "rms_above",
           "dominant_frequency",
           "chattering", "tail"]

# Row k: plant outputs at t_k and the controller outputs of the sample taken at
# t_k (the force held over [t_k, t_k+1)). The last row repeats the last force.
_SIGNALS = tuple(v for fmu in (interface.PLANT, interface.CONTROLLER) for v in fmu
                 if v.causality == "output" and v.type == "Real")
FIELDS = ("t", *(v.name for v in _SIGNALS))
UNITS = ("s", *(v.unit for v in _SIGNALS))
RESULT_DTYPE = np.dtype([(name, "f8") for name in FIELDS])

INDEX_COLUMNS = ("iae_x1", "iae_x3", "itae_x1", "itae_x3", "beta_hat_end",
                 "u_total_variation", "x3_peak")
INDEX_UNITS = ("deg s", "m s", "deg s^2", "m s^2",
               interface.variable(interface.CONTROLLER, "beta_hat").unit,
               interface.variable(interface.CONTROLLER, "u").unit, "m")
CHATTERING_COLUMNS = ("u_tv_per_s", "u_rms_above_50hz", "s1_band", "u_reversals",
                      "u_step_p50")
CHATTERING_UNITS = ("N/s", "N", interface.variable(interface.CONTROLLER, "S1").unit, "1", "N")

# [s]: Welch's segments for a force's PSD (0.25 Hz bins), its figure's and its peak's.
PSD_SEGMENT_S = 4.0

# At rest over the tail of a run: the pole's rate and the cart's speed stay below these.
REST_OMEGA_DEG_S = 5.0
REST_V = 1.0


def as_result(rows) -> np.ndarray:
    """A structured array from an ``(n, len(FIELDS))`` float array."""
    rows = np.ascontiguousarray(rows, dtype="f8")
    return rows.view(RESULT_DTYPE).reshape(-1)


CSV_ROW_BYTES = 24 * len(FIELDS) + len(FIELDS) + 1   # a row's most: 24 characters a float
CHUNK_ROWS = 10_000           # rows converted to Python floats at a time when written


def write_csv(result: np.ndarray, path) -> None:
    """Write a result as CSV with a header of the field names, full precision; a chunk of
    rows at a time (a whole long result as Python floats would take ~5 times its memory)."""
    write_rows(path, FIELDS, (row for k in range(0, len(result), CHUNK_ROWS)
                              for row in result[k:k + CHUNK_ROWS].tolist()))


def write_csv_header(f) -> None:
    """Write the header row: the bare names of ``FIELDS`` (their units: ``UNITS``)."""
    csv.writer(f).writerow(FIELDS)


def append_csv_rows(f, result: np.ndarray) -> None:
    """Append rows (a ``RESULT_DTYPE`` array) to an open CSV file, full precision."""
    csv.writer(f).writerows(map(cells, result.tolist()))


def read_csv(path) -> np.ndarray:
    """Read a CSV written by :func:`write_csv` back as a ``RESULT_DTYPE`` array."""
    columns = read_columns(path, FIELDS)
    return as_result(np.column_stack([columns[name] for name in FIELDS]))


def indices(result: np.ndarray) -> dict:
    """The indices of ``docs/reading.md`` over the whole result.

    ``IAE = int |x| dt`` and ``ITAE = int t |x| dt`` by the trapezoidal rule,
    ``x1`` in degrees and ``x3`` in metres; ``beta_hat_end`` the adaptive gain
    at the end; ``u_total_variation = sum |u_k - u_(k-1)|`` [N];
    ``x3_peak = max |x3|`` [m].
    """
    t = result["t"]
    x1 = np.abs(np.degrees(result["theta"]))
    x3 = np.abs(result["x"])
    return {
        "iae_x1": float(np.trapezoid(x1, t)),
        "iae_x3": float(np.trapezoid(x3, t)),
        "itae_x1": float(np.trapezoid(t * x1, t)),
        "itae_x3": float(np.trapezoid(t * x3, t)),
        "beta_hat_end": float(result["beta_hat"][-1]),
        "u_total_variation": float(np.abs(np.diff(result["u"])).sum()),
        "x3_peak": float(x3.max()),
    }



class RunningIndices:
    """:func:`indices` over a result that arrives in consecutive chunks.

    Each chunk is joined to the last row of the one before, so the integrals and
    the total variation cover every interval once; equal to :func:`indices` of
    the whole result up to the rounding of the partial sums.
    """

    _SUMS = ("iae_x1", "iae_x3", "itae_x1", "itae_x3", "u_total_variation")

    def __init__(self):
        self._last = None
        self.values = None

    def add(self, chunk: np.ndarray) -> None:
        if len(chunk) == 0:
            return
        joined = chunk if self._last is None else np.concatenate([self._last, chunk])
        self._last = chunk[-1:].copy()
        part = indices(joined)
        if self.values is None:
            self.values = part
            return
        for key in self._SUMS:
            self.values[key] += part[key]
        self.values["x3_peak"] = max(self.values["x3_peak"], part["x3_peak"])
        self.values["beta_hat_end"] = part["beta_hat_end"]


def late_start(t_end: float, after: float = 1.0) -> float:
    """Where :func:`chattering` starts measuring: ``after``, or half of a shorter run."""
    return min(after, t_end / 2)


def total_variation_per_s(t, u, after: float) -> float:
    """Total variation of ``u`` over ``t >= after``, per second of that span [unit of u / s]."""
    t, u = np.asarray(t), np.asarray(u)
    late = t >= after
    duration = t[-1] - after if len(t) else 0.0
    return float(np.abs(np.diff(u[late])).sum() / duration) if duration > 0 else math.nan


def _held(t, u, after: float, resolution: float) -> np.ndarray:
    """``u`` held between its samples at ``t``, resampled every ``resolution`` s over
    ``after <= t < t[-1]`` (empty when nothing is there)."""
    if not len(t):
        return np.empty(0)
    last = np.searchsorted(t, np.arange(after, t[-1], resolution), side="right")
    last -= 1                            # in place: the summary scores long logs
    return u[np.clip(last, 0, len(u) - 1, out=last)]


def psd(t, u, after: float, resolution: float = 1e-3,
        segment_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The one-sided power spectral density of ``u`` over ``t >= after``, from ``u`` held
    between its samples and resampled every ``resolution`` s.

    Parameters
    ----------
    t, u : array_like
        The samples' times [s] (increasing) and values.
    after : float
        Where the stretch starts [s]; it ends at ``t[-1]``.
    resolution : float
        The resampling period [s] (a slow controller's staircase counts, as the cart
        feels it).
    segment_s : float or None
        None: one segment, the whole stretch, without a window (the periodogram, whose bins
        sum exactly to the variance: :func:`rms_above`). Else Welch's estimate: the average
        of Hann-windowed segments of this length [s], overlapping by half, each less its
        own mean (one segment of the whole stretch if that is shorter).

    Returns
    -------
    freqs : numpy.ndarray
        The bins' frequencies [Hz], 0 to the Nyquist frequency of ``resolution``.
    psd : numpy.ndarray
        The density [unit of u squared / Hz], the mean removed, every bin but 0 doubled:
        the periodogram's ``sum(psd) * freqs[1]`` is the variance, Welch's about it. The
        Nyquist bin of an even length is doubled too, as :func:`rms_above` always had it
        (so a +-A alternation at every grid point reads A sqrt(2) there, not A).

    Raises
    ------
    ValueError
        For a ``resolution`` or ``segment_s`` that is no finite number > 0.
    """
    for name, v in (("resolution", resolution), ("segment_s", segment_s)):
        if v is not None and (isinstance(v, bool) or not (
                isinstance(v, (int, float)) and math.isfinite(v) and v > 0)):
            raise InvalidValueError(f"{name}={v!r} is not allowed: a finite number > 0 [s]")
    held = _held(np.asarray(t, float), np.asarray(u, float), after, resolution)
    if len(held) < 2:
        return np.empty(0), np.empty(0)
    if segment_s is None:                # the periodogram: no window (its power is n)
        n = len(held)
        held -= held.mean()              # in place: the summary scores long logs
        density = np.abs(np.fft.rfft(held)) ** 2 * (resolution / n)
    else:                                # one segment at a time: memory of one segment
        n = min(len(held), max(2, round(segment_s / resolution)))
        window = np.hanning(n + 1)[:-1]  # periodic Hann, as scipy.signal.welch
        starts = range(0, len(held) - n + 1, max(1, n // 2))
        density = np.zeros(n // 2 + 1)
        for s in starts:
            segment = held[s:s + n]
            density += np.abs(np.fft.rfft((segment - segment.mean()) * window)) ** 2
        density *= resolution / (np.sum(window ** 2) * len(starts))
    density[1:] *= 2.0                   # one-sided: the negative frequencies folded in
    return np.fft.rfftfreq(n, resolution), density


def rms_above(t, u, after: float, cutoff_hz: float = 50.0, resolution: float = 1e-3) -> float:
    """RMS of the content of ``u`` above ``cutoff_hz`` over ``t >= after``, from ``u`` held
    between its samples and resampled every ``resolution`` s (a slow controller's staircase
    counts, as the cart feels it): Parseval over the periodogram of :func:`psd`, the mean
    removed [unit of u]. NaN when the stretch holds fewer than two resampled points."""
    freqs, density = psd(t, u, after, resolution)
    if not len(freqs):
        return math.nan
    return float(np.sqrt(np.sum(density[freqs > cutoff_hz]) * freqs[1]))


def dominant_frequency(t, u, after: float, cutoff_hz: float, resolution: float = 1e-3,
                       segment_s: float = PSD_SEGMENT_S) -> float:
    """The frequency [Hz] of the largest peak of Welch's :func:`psd` of ``u`` above
    ``cutoff_hz`` over ``t >= after`` (segments of ``segment_s``, as a PSD figure draws it);
    NaN when no bin is above the cut-off or there is no content there."""
    freqs, density = psd(t, u, after, resolution, segment_s)
    high = freqs > cutoff_hz
    if not high.any() or not np.max(density[high]) > 0:
        return math.nan
    return float(freqs[high][np.argmax(density[high])])


def chattering(result: np.ndarray, after: float = 1.0, cutoff_hz: float = 50.0,
               resolution: float = 1e-3) -> dict:
    """Chattering of a run past its first swing (``t >= after``, or the second half of a
    run shorter than ``2 after``).

    ``u_tv_per_s``: total variation of ``u`` over that part, per second [N/s];
    ``u_rms_above_50hz``: RMS of the force's content above ``cutoff_hz`` [N], from
    the zero-order-hold force resampled every ``resolution`` s (so a 10 ms
    controller's staircase counts, as the cart feels it); ``s1_band``: ``max |S1|``
    over the last half of the run [rad/s]; ``u_reversals``: the fraction of
    consecutive non-zero steps of ``u`` (past ``after``) that change direction (1
    for a limit cycle of two samples, near 0 for a smooth force); ``u_step_p50``:
    the median ``|u_k - u_(k-1)|`` there [N].
    """
    t, u = result["t"], result["u"]
    after = late_start(t[-1], after)
    late = t >= after
    tv = total_variation_per_s(t, u, after)
    rms = rms_above(t, u, after, cutoff_hz, resolution)
    half = t >= t[-1] / 2
    steps = np.diff(u[late])
    moving = np.sign(steps[steps != 0])
    reversals = float(np.mean(moving[1:] != moving[:-1])) if len(moving) > 1 else math.nan
    return {"u_tv_per_s": tv, "u_rms_above_50hz": rms,
            "s1_band": float(np.abs(result["S1"][half]).max()),
            "u_reversals": reversals,
            "u_step_p50": float(np.median(np.abs(steps))) if len(steps) else math.nan}


def tail(result: np.ndarray, window: float = 2.0) -> dict:
    """What the last ``window`` seconds of a run show (the whole run if it is shorter).

    Returns ``window`` (the span used [s]), ``whole_run`` (True when the run is no
    longer than ``window``, so the "tail" includes the start), the mean and the
    largest magnitude of ``theta`` [deg] and the mean of ``x`` [m] there, the
    largest ``|omega|`` [deg/s] and ``|v|`` [m/s], and ``at_rest``: the tail
    excludes the start and stays within ``REST_OMEGA_DEG_S`` and ``REST_V``.
    """
    t = result["t"]
    start = t[-1] - window
    whole = start <= t[0]
    part = result[t >= start]
    omega = float(np.degrees(np.abs(part["omega"]).max()))
    v = float(np.abs(part["v"]).max())
    return {"window": float(min(window, t[-1] - t[0])), "whole_run": bool(whole),
            "theta_mean_deg": float(np.degrees(part["theta"].mean())),
            "theta_max_deg": float(np.degrees(np.abs(part["theta"]).max())),
            "theta_end_deg": float(np.degrees(part["theta"][-1])),
            "x_mean": float(part["x"].mean()), "omega_max_deg": omega, "v_max": v,
            "at_rest": bool(not whole and omega <= REST_OMEGA_DEG_S and v <= REST_V)}
