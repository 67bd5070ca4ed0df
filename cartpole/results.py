"""Closed-loop results: one record layout, CSV and the performance indices."""
from __future__ import annotations

import csv

import numpy as np

# Row k: plant outputs at t_k and the controller outputs of the sample taken at
# t_k (the force held over [t_k, t_k+1)). The last row repeats the last force.
FIELDS = ("t", "theta", "omega", "x", "v", "u", "S1", "S2", "z", "beta_hat", "w")
UNITS = ("s", "rad", "rad/s", "m", "m/s", "N", "rad/s", "m/s", "rad", "rad/s2", "rad/s2")
RESULT_DTYPE = np.dtype([(name, "f8") for name in FIELDS])

INDEX_COLUMNS = ("iae_x1", "iae_x3", "itae_x1", "itae_x3", "beta_hat_end",
                 "u_total_variation", "x3_peak")


def as_result(rows) -> np.ndarray:
    """A structured array from an ``(n, len(FIELDS))`` float array."""
    rows = np.ascontiguousarray(rows, dtype="f8")
    return rows.view(RESULT_DTYPE).reshape(-1)


def write_csv(result: np.ndarray, path) -> None:
    """Write a result as CSV with a header of the field names, full precision."""
    with open(path, "w", newline="") as f:
        write_csv_header(f)
        append_csv_rows(f, result)


def write_csv_header(f) -> None:
    csv.writer(f).writerow(FIELDS)


def append_csv_rows(f, result: np.ndarray) -> None:
    """Append rows (a ``RESULT_DTYPE`` array) to an open CSV file, full precision."""
    w = csv.writer(f)
    for row in result.tolist():
        w.writerow([repr(v) for v in row])


def read_csv(path) -> np.ndarray:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return data.astype(RESULT_DTYPE)


def indices(result: np.ndarray) -> dict:
    """The indices of READING.md over the whole result.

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
