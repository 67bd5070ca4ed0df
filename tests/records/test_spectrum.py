"""The force's spectrum: the PSD, the RMS above a cut-off and the dominant frequency, on
signals whose answer is known analytically."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cartpole.results.records import PSD_SEGMENT_S, dominant_frequency, psd, rms_above

PERIOD = 1e-3


def sine_on_a_ramp(amplitude, freq_hz, phase=0.0, slope=0.02, seconds=12.0):
    t = np.arange(round(seconds / PERIOD)) * PERIOD
    return t, amplitude * np.sin(2 * np.pi * freq_hz * t + phase) + 1.0 + slope * t


@settings(max_examples=25, deadline=None)
@given(amplitude=st.floats(0.2, 5.0), freq_hz=st.floats(3.0, 40.0),
       phase=st.floats(0.0, 2 * math.pi), slope=st.floats(-0.02, 0.02))
def test_a_sine_on_a_slow_ramp_has_its_rms_and_frequency_above_2hz(amplitude, freq_hz, phase,
                                                                    slope):
    t, u = sine_on_a_ramp(amplitude, freq_hz, phase, slope)
    assert rms_above(t, u, 2.0, cutoff_hz=2.0, resolution=PERIOD) == pytest.approx(
        amplitude / math.sqrt(2), rel=0.02)
    freqs, _ = psd(t, u, 2.0, PERIOD, segment_s=PSD_SEGMENT_S)      # the peak's bins
    assert abs(dominant_frequency(t, u, 2.0, 2.0, PERIOD) - freq_hz) <= freqs[1]


def test_a_force_with_nothing_above_2hz_has_no_rms_or_peak_there():
    t = np.arange(22_000) * PERIOD                 # 20 s after 2 s: whole cycles of 0.5 Hz
    u = 2.0 * np.sin(2 * np.pi * 0.5 * t) + 0.3
    assert rms_above(t, u, 2.0, cutoff_hz=2.0, resolution=PERIOD) < 2e-3
    flat = np.full_like(t, 1.5)
    assert rms_above(t, flat, 2.0, cutoff_hz=2.0, resolution=PERIOD) == 0.0
    assert math.isnan(dominant_frequency(t, flat, 2.0, 2.0, PERIOD))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=3, max_size=400), st.booleans())
def test_the_periodogram_sums_to_the_variance_of_the_held_force(values, odd):
    """Parseval over the whole band (the Nyquist bin of an even length doubled, as
    rms_above always had it)."""
    u = np.array(values + ([0.0] if odd == (len(values) % 2 == 0) else []))
    t = np.arange(len(u) + 1) * PERIOD
    u = np.append(u, u[-1])                        # the last sample's hold closes the grid
    freqs, density = psd(t, u, 0.0, PERIOD)
    held = u[:-1]
    nyquist = density[-1] * freqs[1] / 2 if len(held) % 2 == 0 else 0.0
    assert np.sum(density) * freqs[1] - nyquist == pytest.approx(np.var(held), abs=1e-9)
    assert rms_above(t, u, 0.0, cutoff_hz=-1.0, resolution=PERIOD) ** 2 == pytest.approx(
        np.sum(density) * freqs[1], abs=1e-9)


def test_welch_is_scipys_but_for_the_nyquist_bin():
    signal = pytest.importorskip("scipy.signal")
    t, u = sine_on_a_ramp(1.0, 8.6, seconds=10.0)
    u = u + np.random.default_rng(3).normal(0, 0.2, len(u))
    freqs, density = psd(t, u, 0.0, PERIOD, segment_s=2.0)
    held = u[:-1]                  # the samples themselves: the grid stops before the last
    f, p = signal.welch(held, fs=1 / PERIOD, window="hann", nperseg=2000, noverlap=1000,
                        detrend="constant")
    assert np.allclose(freqs, f) and np.allclose(density[:-1], p[:-1])


def test_a_slow_controllers_staircase_is_resampled():
    """A 10 ms controller at 1 ms: the held force's spectrum reaches 500 Hz."""
    t = np.arange(0, 5.0, 0.01)
    u = np.sin(2 * np.pi * 9 * t)
    freqs, _ = psd(t, u, 0.0, PERIOD)
    assert freqs[-1] == pytest.approx(500.0)
    assert rms_above(t, u, 0.0, 2.0, PERIOD) == pytest.approx(1 / math.sqrt(2), rel=0.02)


def test_too_little_to_measure_is_nan_and_a_bad_period_is_refused():
    assert math.isnan(rms_above([], [], 0.0, 2.0))
    assert math.isnan(rms_above([0.0, 1e-3], [1.0, 2.0], 0.0, 2.0))     # one point held
    assert math.isnan(dominant_frequency([0.0], [1.0], 0.0, 2.0))
    for bad in (0.0, -1e-3, math.nan, True):
        with pytest.raises(ValueError, match=f"resolution={bad!r} is not allowed"):
            psd([0.0, 1.0], [0.0, 1.0], 0.0, resolution=bad)
    with pytest.raises(ValueError, match="segment_s=0 is not allowed"):
        psd([0.0, 1.0], [0.0, 1.0], 0.0, segment_s=0)
