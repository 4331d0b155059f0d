"""Tracking and chattering metrics (docs/acceptance.md in code)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stewartd.studies.metrics import (
    analysis_window,
    axis_tracking,
    chattering,
    common_period_s,
    fit_sines,
    leg_tracking,
    plot_tracking,
    saturated_fraction,
    wrap_deg,
)

FS_HZ = 1000.0
PAPER_F = (0.2, 0.6)


def paper_signal(t, delay_s=0.0, gain=1.0):
    """The paper's excitation sin(0.2*2*pi*t) + 0.5*sin(0.6*2*pi*t), optionally delayed."""
    tt = np.asarray(t) - delay_s
    return gain * (np.sin(2 * np.pi * 0.2 * tt) + 0.5 * np.sin(2 * np.pi * 0.6 * tt))


@pytest.fixture(scope="module")
def t30():
    """t in [0, 30] s at 1 kHz, both ends included (30001 samples)."""
    return np.arange(30001) / FS_HZ


# --- common period -------------------------------------------------------------------------


@pytest.mark.parametrize("freqs, period", [((0.2, 0.6), 5.0), ((0.4,), 2.5), ((0.2, 0.3), 10.0),
                                           ((0.6,), 5.0 / 3.0)])
def test_common_period(freqs, period):
    # Exact rational arithmetic: the only rounding is the final float conversion.
    assert common_period_s(freqs) == pytest.approx(period, rel=1e-15)


@pytest.mark.parametrize("freqs", [(0.2, 0.0), (-0.2,), (float("nan"),), ()])
def test_common_period_rejects_bad_frequencies(freqs):
    with pytest.raises(ValueError):
        common_period_s(freqs)


# --- analysis window -----------------------------------------------------------------------


def test_window_is_five_whole_periods_after_settling_and_ends_at_the_end(t30):
    i0, i1 = analysis_window(t30, PAPER_F, settle_s=5.0)
    assert i1 == t30.size                  # ends at the last sample
    assert i1 - i0 == 25000                # 25 s at 1 kHz: 5 common periods, no repeated phase
    assert t30[i0] >= 5.0                  # nothing from the settling time
    assert t30[i0] == pytest.approx(5.001, abs=1e-12)


def test_window_respects_start_and_end(t30):
    # Profile starts at 2 s, settles until 7 s, record cut at 24.9995 s: 18 s left, 3 periods.
    i0, i1 = analysis_window(t30, PAPER_F, settle_s=5.0, start_s=2.0, end_s=24.9995)
    assert t30[i1 - 1] == pytest.approx(24.999, abs=1e-12)
    assert i1 - i0 == 15000
    assert t30[i0] >= 7.0


def test_window_without_frequencies_only_discards_settling(t30):
    i0, i1 = analysis_window(t30, (), settle_s=5.0)
    assert (t30[i0], i1) == (5.0, t30.size)


def test_window_raises_when_no_period_fits():
    t = np.arange(9001) / FS_HZ  # 9 s: 4 s after settling, less than one 5 s period
    with pytest.raises(ValueError, match="common period"):
        analysis_window(t, PAPER_F, settle_s=5.0)


# --- sine fits -----------------------------------------------------------------------------


def _synthetic(t, amp, phase, offset):
    return offset + sum(a * np.sin(2 * np.pi * f * t + p) for f, a, p in zip(PAPER_F, amp, phase))


def test_fit_sines_is_exact_on_noiseless_signals():
    # Deliberately not whole periods: the model is exact, so the fit is exact anyway.
    t = 3.3 + np.arange(7777) / FS_HZ
    amp, phase, offset = np.array([1.3, 0.4]), np.array([0.7, -2.9]), -0.25
    fit = fit_sines(t, _synthetic(t, amp, phase, offset), PAPER_F)
    # 1e-9: a well-conditioned 5-column least squares on O(1) data is good to ~1e-13.
    np.testing.assert_allclose(fit.amplitude, amp, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fit.phase_rad, phase, rtol=0, atol=1e-9)
    assert fit.offset == pytest.approx(offset, abs=1e-9)
    assert fit.residual_rms < 1e-9


def test_fit_sines_with_noise_within_statistical_tolerance():
    rng = np.random.default_rng(20240601)
    t = np.arange(25000) / FS_HZ  # 25 s, 5 common periods
    amp, phase, offset, sigma = np.array([1.0, 0.5]), np.array([0.3, 1.2]), 0.1, 0.05
    x = _synthetic(t, amp, phase, offset) + rng.normal(0.0, sigma, t.size)
    fit = fit_sines(t, x, PAPER_F)
    # Standard errors for N samples of white noise: amplitude and offset-scale sigma*sqrt(2/N)
    # ~ 4.5e-4, offset sigma/sqrt(N) ~ 3.2e-4, phase sigma*sqrt(2/N)/A. Allow 5 standard errors.
    se = sigma * math.sqrt(2.0 / t.size)
    np.testing.assert_allclose(fit.amplitude, amp, rtol=0, atol=5 * se)
    assert np.all(np.abs(fit.phase_rad - phase) < 5 * se / amp)
    assert fit.offset == pytest.approx(offset, abs=5 * sigma / math.sqrt(t.size))
    # The residual RMS estimates sigma; its relative standard error is 1/sqrt(2N) ~ 0.45 %.
    assert fit.residual_rms == pytest.approx(sigma, rel=0.025)


def test_fit_sines_rejects_inseparable_frequencies():
    t = np.arange(1000) / FS_HZ
    with pytest.raises(ValueError, match="separated"):
        fit_sines(t, np.sin(2 * np.pi * 0.2 * t), (0.2, 0.2))


# --- axis tracking -------------------------------------------------------------------------


def test_half_amplitude_delayed_response(t30):
    res = axis_tracking(t30, paper_signal(t30), paper_signal(t30, delay_s=0.25, gain=0.5),
                        PAPER_F)
    # Analytic signals, exact model: 1e-6 leaves room only for rounding.
    np.testing.assert_allclose(res["amplitude_error"], [0.5, 0.5], rtol=0, atol=1e-6)
    np.testing.assert_allclose(res["amplitude_ratio"], [0.5, 0.5], rtol=0, atol=1e-6)
    # A delay tau lags by 360 f tau degrees: 18 deg at 0.2 Hz, 54 deg at 0.6 Hz.
    np.testing.assert_allclose(res["phase_lag_deg"], [18.0, 54.0], rtol=0, atol=1e-6)
    assert res["samples"] == 25000
    assert res["window_s"] == pytest.approx([5.001, 30.001], abs=1e-9)


def test_leading_response_has_negative_lag(t30):
    res = axis_tracking(t30, paper_signal(t30), paper_signal(t30, delay_s=-0.25), PAPER_F)
    np.testing.assert_allclose(res["phase_lag_deg"], [-18.0, -54.0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(res["amplitude_error"], [0.0, 0.0], rtol=0, atol=1e-6)


def test_lag_is_unwrapped_across_the_atan2_branch_cut(t30):
    # Command phases near -170 deg: the response phase (-188, -224 deg) comes back from atan2
    # as +172, +136 deg. The raw difference is -342 / -306 deg; the lag must still be 18 / 54.
    def sig(t, d):
        return (np.sin(2 * np.pi * 0.2 * (t - d) - np.radians(170))
                + 0.5 * np.sin(2 * np.pi * 0.6 * (t - d) - np.radians(170)))

    res = axis_tracking(t30, sig(t30, 0.0), sig(t30, 0.25), PAPER_F)
    np.testing.assert_allclose(res["phase_lag_deg"], [18.0, 54.0], rtol=0, atol=1e-6)


def test_lag_beyond_half_a_period_wraps_to_a_lead(t30):
    # 1.0 s at 0.6 Hz is 216 deg of lag, which a sine fit reads as 144 deg of lead.
    res = axis_tracking(t30, paper_signal(t30), paper_signal(t30, delay_s=1.0), PAPER_F)
    np.testing.assert_allclose(res["phase_lag_deg"], [72.0, -144.0], rtol=0, atol=1e-6)


def test_wrap_deg_interval_is_half_open():
    np.testing.assert_array_equal(wrap_deg([180.0, -180.0, 540.0, 190.0, -190.0, 0.0, 360.0]),
                                  [180.0, 180.0, 180.0, -170.0, 170.0, 0.0, 0.0])


def test_rms_and_peak_error_are_scaled(t30):
    # Response = command + 1 mm bias on the window plus a 3 mm spike; report in mm (scale 1e3).
    cmd = 0.02 * paper_signal(t30)
    resp = cmd + 0.001
    resp[20000] += 0.002
    res = axis_tracking(t30, cmd, resp, PAPER_F, scale=1e3)
    n = res["samples"]
    assert res["peak_error"] == pytest.approx(3.0, rel=1e-9)
    assert res["rms_error"] == pytest.approx(math.sqrt(((n - 1) * 1.0 + 9.0) / n), rel=1e-9)
    np.testing.assert_allclose(res["command_amplitude"], [20.0, 10.0], rtol=1e-9)


def test_an_axis_without_excitation_reports_nan_not_a_number_of_rounding_errors(t30):
    res = axis_tracking(t30, np.zeros_like(t30), 1e-6 * paper_signal(t30), PAPER_F)
    assert all(math.isnan(v) for v in res["amplitude_error"] + res["phase_lag_deg"])
    assert res["rms_error"] > 0


# --- leg tracking --------------------------------------------------------------------------


def test_leg_tracking_per_leg_and_overall(t30):
    y_d = np.tile(1.5 + 0.01 * paper_signal(t30)[:, None], (1, 6))
    offsets = np.array([0.0, 1.0, -2.0, 0.5, 0.0, 3.0]) * 1e-3
    y_m = y_d + offsets
    y_m[:4000, 0] += 0.5  # a transient in the settling time: must not count
    res = leg_tracking(t30, y_d, y_m)
    np.testing.assert_allclose(res["rms_error_m"], np.abs(offsets), rtol=0, atol=1e-12)
    np.testing.assert_allclose(res["peak_error_m"], np.abs(offsets), rtol=0, atol=1e-12)
    assert res["overall_rms_error_m"] == pytest.approx(math.sqrt(np.mean(offsets**2)), rel=1e-9)
    assert res["overall_peak_error_m"] == pytest.approx(3e-3, rel=1e-9)
    assert res["window_s"][0] == 5.0  # settle only, no frequencies
    with_f = leg_tracking(t30, y_d, y_m, frequencies_hz=PAPER_F)
    assert with_f["samples"] == 25000


# --- chattering ----------------------------------------------------------------------------


def test_rms_above_20hz_of_a_50hz_ripple_on_a_slow_command():
    t = np.arange(30000) / FS_HZ  # 30 s, whole periods of 0.2 Hz and 50 Hz
    ripple = np.array([1.0, 0.5, 2.0, 1.0, 0.25, 1.5])
    v = 5.0 * np.sin(2 * np.pi * 0.2 * t)[:, None] + ripple * np.sin(2 * np.pi * 50.0 * t)[:, None]
    res = chattering(t, v)
    # 1 % as asked; the bin-aligned FFT is in fact exact to rounding.
    np.testing.assert_allclose(res["rms_above"], ripple / math.sqrt(2), rtol=0.01)
    assert res["rms_above"][0] == pytest.approx(1 / math.sqrt(2), rel=0.01)
    assert res["mean_rms_above"] == pytest.approx(np.mean(ripple) / math.sqrt(2), rel=0.01)
    assert res["method"] == "FFT, one-sided, bins above 20 Hz"


def test_the_slow_command_and_its_offset_contribute_nothing_above_20hz():
    t = np.arange(30000) / FS_HZ
    v = np.tile((2.0 + 5.0 * np.sin(2 * np.pi * 0.2 * t))[:, None], (1, 6))
    res = chattering(t, v)
    # 1e-9 V: rounding only (a 5 V sine's rounding noise is ~1e-15 V per sample).
    assert max(res["rms_above"]) < 1e-9


def test_cutoff_is_strict_and_start_s_excludes_earlier_samples():
    t = np.arange(20000) / FS_HZ
    slow = np.sin(2 * np.pi * 15.0 * t)                   # below the cutoff: not counted
    burst = np.where(t < 5.0, np.sin(2 * np.pi * 50.0 * t), 0.0)
    res = chattering(t, np.column_stack([slow, burst, np.sin(2 * np.pi * 25.0 * t)]))
    assert res["rms_above"][0] < 1e-9
    assert res["rms_above"][2] == pytest.approx(1 / math.sqrt(2), rel=1e-9)
    assert res["rms_above"][1] > 0.3                       # the burst counts over the whole record
    late = chattering(t, np.column_stack([slow, burst]), start_s=5.0)
    assert late["rms_above"][1] < 1e-9                     # ... and not after 5 s
    with pytest.raises(ValueError, match="Nyquist"):
        chattering(t, burst, cutoff_hz=500.0)  # Nyquist itself: no bin is above it


def test_the_nyquist_bin_is_counted_once():
    # +-1 V alternating at 1 kHz sampling is a 500 Hz tone entirely in the Nyquist bin: RMS 1 V
    # (counting that bin twice, like the others, would give sqrt(2)).
    t = np.arange(1000) / FS_HZ
    res = chattering(t, np.where(np.arange(1000) % 2 == 0, 1.0, -1.0))
    assert res["rms_above"] == pytest.approx([1.0], rel=1e-12)


def test_total_variation_of_a_triangle_wave():
    # 1 Hz triangle between -2 V and +2 V: 8 V of travel per period, so 8 V/s. Its corners
    # (every 0.25 s) fall on samples, so the sampled total variation is exact.
    t = np.arange(10001) / FS_HZ
    tri = np.interp(t % 1.0, [0.0, 0.25, 0.75, 1.0], [0.0, 2.0, -2.0, 0.0])
    res = chattering(t, np.column_stack([tri, 0.5 * tri]))
    np.testing.assert_allclose(res["total_variation_per_s"], [8.0, 4.0], rtol=1e-9)


# --- saturation ----------------------------------------------------------------------------


def test_saturated_fraction_counts_rows_with_any_valve_at_a_rail():
    v = np.zeros((5, 6))
    v[1, 2] = -10.0                   # exactly at the low rail
    v[2, 5], v[2, 4] = 9.995, 9.999   # two valves within 0.01 of the high rail: the row counts once
    v[4, 0] = 9.98                    # close, but outside a 0.01 tolerance
    assert saturated_fraction(v, -10.0, 10.0, 0.01) == pytest.approx(2 / 5)
    assert saturated_fraction(v, -10.0, 10.0, 0.0) == pytest.approx(1 / 5)
    assert saturated_fraction(v, -10.0, 10.0, 0.05) == pytest.approx(3 / 5)
    # Per-valve rails: valve 0 saturates at 9.98, the others at +-10.
    hi = np.array([9.98, 10, 10, 10, 10, 10])
    assert saturated_fraction(v, -10.0, hi, 0.0) == pytest.approx(2 / 5)


# --- plot ----------------------------------------------------------------------------------


def test_plot_tracking_writes_a_png(tmp_path, t30):
    names = ("roll", "pitch", "yaw")
    cmd = {n: paper_signal(t30) for n in names}
    resp = {n: paper_signal(t30, delay_s=0.25, gain=0.5) for n in names}
    out = plot_tracking(tmp_path / "tracking.png", t30, cmd, resp,
                        {n: "deg" for n in names}, "paper-angular, PD")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 10_000  # three axes of curves, labels and legends: tens of kB


def test_plot_tracking_requires_a_response_and_unit_per_axis(tmp_path, t30):
    with pytest.raises(ValueError, match="response"):
        plot_tracking(tmp_path / "x.png", t30, {"roll": t30}, {}, {"roll": "deg"}, "x")
    with pytest.raises(ValueError, match="unit"):
        plot_tracking(tmp_path / "x.png", t30, {"roll": t30}, {"roll": t30}, {}, "x")
