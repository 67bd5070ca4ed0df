"""How a HIL log balances: the figures of its balanced stretch, for every reader of "balanced".

One scoring of a log (:func:`balance_quality`, from the columns of
:func:`cartpole.hil.master.read_log`) serves the HIL summary and ``cartpole hil``'s closing
line (:mod:`cartpole.hil.master`) and the rig study's rows and targets
(:mod:`cartpole.studies.rig_study`), so that both read the same numbers. The force's
spectrum comes from :mod:`cartpole.results.records` (:func:`~cartpole.results.records.psd`).

The balanced stretch starts :data:`SETTLE_S` after the FMU took over (the catch, or the
swing-up's handover) and runs to the end of the log; every force figure is taken over it.
A sliding-mode law can hold the pole with a force that oscillates at 8-9 Hz: that passes
through a 20 ms moving average and changes sign only twice a cycle, so the figures a
control engineer reads are the force's RMS above :data:`FORCE_CUTOFF_HZ`, its dominant
frequency and its peak-to-peak.
"""
from __future__ import annotations

import math
from array import array

import numpy as np

from cartpole.errors import InvalidValueError
from cartpole.results.csvio import iter_columns
from cartpole.results.records import dominant_frequency, rms_above, total_variation_per_s

__all__ = ["SETTLE_S", "MIN_STRETCH_S", "FORCE_CUTOFF_HZ", "MA_WINDOW_S", "FORCE_METRICS",
           "METRICS", "balance_quality", "force_figures", "log_force_figures"]

SETTLE_S = 2.0          # [s]: the balanced stretch starts SETTLE_S after the FMU took over
MIN_STRETCH_S = 1.0     # [s]: the shortest stretch judged (its spectrum's bins 1 Hz apart)
FORCE_CUTOFF_HZ = 2.0   # [Hz]: the force's content above it is oscillation, not balancing
MA_WINDOW_S = 0.020     # [s]: the moving average the force's chatter is measured against
# The force that reached the rig and the angle, over the balanced stretch.
FORCE_METRICS = ("u_rms_above_2hz_n", "u_dominant_hz", "u_peak_to_peak_n", "theta_std_deg")
METRICS = (*FORCE_METRICS, "sign_change_share", "u_rms_above_ma_n", "at_limit_share",
           "u_tv_per_s", "u_rms_above_50hz", "iae_theta_deg_s", "max_abs_x_m",
           "max_abs_theta_last10_deg")


def balance_quality(cols: dict, u_max: float, settle_s: float = SETTLE_S) -> dict:
    """How a HIL log balances, from its columns (:func:`cartpole.hil.master.read_log`).

    Parameters
    ----------
    cols : dict
        The log's ``t_sample``, ``mode``, ``theta``, ``x`` and ``u_applied``.
    u_max : float
        The rig's force limit [N].
    settle_s : float
        Where the balanced stretch starts after the FMU took over [s].

    Returns
    -------
    dict
        Over the balanced stretch (from ``settle_s`` after the FMU took over, its mode
        ``mode == "balance"``, to the end), of the force that reached the rig
        (``u_applied``), :func:`force_figures` and: ``sign_change_share``, the share of
        samples whose force has the other sign than the sample before; ``u_rms_above_ma_n``,
        the RMS of the force minus its moving average over :data:`MA_WINDOW_S` [N];
        ``at_limit_share``, the share of samples at ``u_max``; ``u_tv_per_s`` [N/s];
        ``u_rms_above_50hz`` [N]. Each is NaN when the stretch is shorter than
        :data:`MIN_STRETCH_S` (the run balanced less than ``settle_s + MIN_STRETCH_S``).
        Over the balancing: ``iae_theta_deg_s``; ``max_abs_theta_last10_deg`` over the last
        10 s (the balancing's second half if that is shorter than 20 s). Over the whole
        run: ``max_abs_x_m``. ``balance_start_s``: when the FMU took over (NaN, and every
        balancing figure NaN, if it never did).

    Raises
    ------
    ValueError
        For a ``u_max`` that is no finite number > 0, or a ``settle_s`` < 0.
    """
    _check("u_max", u_max, lambda v: v > 0, "a finite number > 0 [N]")
    _check("settle_s", settle_s, lambda v: v >= 0, "a finite number >= 0 [s]")
    t = np.asarray(cols["t_sample"], float)
    u = np.asarray(cols["u_applied"], float)
    theta = np.asarray(cols["theta"], float)
    x = np.asarray(cols["x"], float)
    balancing = np.array([m == "balance" for m in cols["mode"]], bool)
    out = dict.fromkeys(METRICS, math.nan)
    out["max_abs_x_m"] = float(np.abs(x).max()) if len(x) else math.nan
    out["balance_start_s"] = math.nan
    if not balancing.any():
        return out
    t0 = float(t[balancing][0])
    out["balance_start_s"] = t0
    on = balancing & (t >= t0)
    tb, thb = t[on], theta[on]
    if len(tb) > 1:
        out["iae_theta_deg_s"] = float(np.degrees(np.sum(np.abs(thb[:-1]) * np.diff(tb))))
    # The last 10 s, or the second half of a shorter balancing (its start is the catch).
    last = tb >= max(tb[0], tb[-1] - min(10.0, (tb[-1] - tb[0]) / 2))
    out["max_abs_theta_last10_deg"] = float(np.degrees(np.abs(thb[last]).max()))
    late = on & (t >= t0 + settle_s)    # the stretch, as log_force_figures streams it
    out.update(_stretch_figures(t[late], u[late], theta[late], u_max))
    return out


def force_figures(t, u, theta) -> dict:
    """The force's and the angle's figures over a balanced stretch (its samples ``t`` [s],
    the force that reached the rig ``u`` [N], the angle ``theta`` [rad]); NaN for each when
    the stretch is shorter than :data:`MIN_STRETCH_S`.

    ``u_rms_above_2hz_n``: the RMS of the force's content above :data:`FORCE_CUTOFF_HZ` in
    its one-sided spectrum, the mean removed (Parseval) [N]; ``u_dominant_hz``: the
    frequency of its largest spectral peak above the cut-off [Hz]; ``u_peak_to_peak_n``:
    its largest minus its smallest value [N]; ``theta_std_deg``: the standard deviation of
    the angle [deg].
    """
    t, u, theta = (np.asarray(a, float) for a in (t, u, theta))
    period = _period(t)
    if period is None:
        return dict.fromkeys(FORCE_METRICS, math.nan)
    return {"u_rms_above_2hz_n": rms_above(t, u, t[0], FORCE_CUTOFF_HZ, resolution=period),
            "u_dominant_hz": dominant_frequency(t, u, t[0], FORCE_CUTOFF_HZ, period),
            "u_peak_to_peak_n": float(u.max() - u.min()),
            "theta_std_deg": float(np.degrees(np.std(theta)))}


def log_force_figures(path, settle_s: float = SETTLE_S) -> dict:
    """:func:`force_figures` of the balanced stretch of the HIL log at ``path``, as
    :func:`balance_quality` finds it (the samples under the FMU from ``settle_s`` after its
    first), streamed: memory of three floats a sample of the stretch, not the whole log as
    Python objects (the summary of an hour-long run reads it)."""
    _check("settle_s", settle_s, lambda v: v >= 0, "a finite number >= 0 [s]")
    stretch = {name: array("d") for name in ("t", "u", "theta")}
    t0 = None
    for t, mode, theta, u in iter_columns(path, ("t_sample", "mode", "theta", "u_applied")):
        if mode != "balance":
            continue
        t = float(t)
        t0 = t if t0 is None else t0
        if t >= t0 + settle_s:
            for name, value in (("t", t), ("u", float(u)), ("theta", float(theta))):
                stretch[name].append(value)
    return force_figures(*(np.frombuffer(a, float) if len(a) else np.empty(0)
                           for a in stretch.values()))


def _check(name: str, value, ok, allowed: str) -> None:
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)
                                       and ok(value)):
        raise InvalidValueError(f"{name}={value!r} is not allowed: {allowed}")


def _period(t) -> float | None:
    """The stretch's sample period [s], or None when it spans less than MIN_STRETCH_S (to
    half a period: a sample's jitter)."""
    if len(t) < 2:
        return None
    period = float(np.median(np.diff(t)))
    # Each sample holds its force for a period: the stretch covers t[0] to t[-1] + period.
    return period if t[-1] - t[0] + period >= MIN_STRETCH_S - period / 2 else None


def _stretch_figures(tl, ul, thl, u_max: float) -> dict:
    """Every figure of the balanced stretch (:func:`balance_quality`)."""
    out = force_figures(tl, ul, thl)
    period = _period(tl)
    if period is None:
        return out
    out["sign_change_share"] = float(np.mean(np.sign(ul[1:]) != np.sign(ul[:-1])))
    n = max(1, int(round(MA_WINDOW_S / period)))
    moving = np.convolve(ul, np.ones(n) / n, mode="same")
    edge = slice(n // 2, len(ul) - n // 2) if len(ul) > n else slice(0, len(ul))
    out["u_rms_above_ma_n"] = float(np.sqrt(np.mean((ul - moving)[edge] ** 2)))
    out["at_limit_share"] = float(np.mean(np.abs(ul) >= u_max * (1 - 1e-9)))
    out["u_tv_per_s"] = total_variation_per_s(tl, ul, tl[0])
    out["u_rms_above_50hz"] = rms_above(tl, ul, tl[0])
    return out
