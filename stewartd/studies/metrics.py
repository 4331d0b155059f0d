"""Tracking and chattering metrics, as defined in ``docs/acceptance.md``.

This module *is* that definition in code: the benchmarks, the SIL scenario runner and the
reports call these functions and nothing else computes the figures another way.

Conventions
-----------
- Pure functions on numpy arrays; times in s, signals in whatever unit the caller holds (SI
  inside the project). ``axis_tracking`` takes a ``scale`` so that an error can be reported in
  mm or deg without a second conversion.
- Sampling is assumed uniform (the control loop runs on a fixed period). A sample at ``t[i]``
  stands for the interval ``[t[i], t[i] + dt)``, with ``dt`` the median sample interval, so a
  window of ``n`` samples lasts ``n * dt``. With this convention a window of a whole number of
  periods holds no repeated phase: its sines are exactly orthogonal over the samples, and
  their FFT bins line up.
- Settling: the first ``settle_s`` after the profile starts (``start_s``) are discarded; the
  ramp-in is inside that time. The analysis window is then the longest whole number of common
  periods of the excitation frequencies that fits, and it ends at the last sample (or at
  ``end_s``).
- Phase lag is ``phase(command) - phase(response)`` in degrees, wrapped to ``(-180, 180]``:
  positive when the response lags. A lag of more than half a period cannot be told from a lead
  by a sine fit; it comes out as a negative number.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from stewartd.errors import require_matplotlib

#: frequencies in Hz: a sequence or a 1-D array
Frequencies = Sequence[float] | np.ndarray

__all__ = [
    "SineFit",
    "analysis_window",
    "axis_tracking",
    "chattering",
    "common_period_s",
    "fit_sines",
    "leg_tracking",
    "plot_tracking",
    "saturated_fraction",
    "wrap_deg",
]

# An excitation whose fitted command amplitude is below this fraction of the command's peak is
# treated as absent: its ratio, error and lag are NaN instead of the ratio of two rounding errors.
_ABSENT_REL = 1e-9


# --------------------------------------------------------------------------------------------
# Periods and windows
# --------------------------------------------------------------------------------------------


def _frequencies(frequencies_hz) -> np.ndarray:
    f = np.atleast_1d(np.asarray(frequencies_hz, dtype=float))
    if f.ndim != 1:
        raise ValueError(f"frequencies_hz must be a sequence of numbers, got shape {f.shape}")
    if not np.all(np.isfinite(f)) or np.any(f <= 0):
        raise ValueError(f"frequencies must be finite and positive, got {f.tolist()}")
    return f


def common_period_s(frequencies_hz: Frequencies) -> float:
    r"""The shortest time that is a whole number of periods of every frequency.

    Each frequency is taken as the rational :math:`f_k = p_k / q_k` given by
    ``Fraction(f_k).limit_denominator(1000)``; its period is :math:`q_k / p_k` and the common
    period is

    .. math:: T = \frac{\operatorname{lcm}(q_1, \dots, q_F)}{\gcd(p_1, \dots, p_F)}

    (0.2 and 0.6 Hz: 1/5 and 3/5, so T = 5 s). A frequency that is not close to a fraction with
    a small denominator gives a long period; the sine fit still uses the exact frequency.

    Raises
    ------
    ValueError
        If no frequency is given, or any is not finite and positive.
    """
    f = _frequencies(frequencies_hz)
    if f.size == 0:
        raise ValueError("common_period_s needs at least one frequency")
    fr = [Fraction(float(x)).limit_denominator(1000) for x in f]
    if any(x <= 0 for x in fr):
        raise ValueError(f"frequencies below 1/2000 Hz round to zero: {f.tolist()}")
    num = math.lcm(*(x.denominator for x in fr))
    den = math.gcd(*(x.numerator for x in fr))
    return float(Fraction(num, den))


def _times(t_s) -> tuple[np.ndarray, float]:
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t_s must be a 1-D array of at least 2 samples, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s contains non-finite values")
    d = np.diff(t)
    if np.any(d <= 0):
        raise ValueError("t_s must be strictly increasing")
    return t, float(np.median(d))


def analysis_window(t_s, frequencies_hz: Frequencies, settle_s: float = 5.0,
                    start_s: float = 0.0, end_s: float | None = None) -> tuple[int, int]:
    """Index range ``t_s[i0:i1]`` over which tracking is measured.

    The first ``settle_s`` after ``start_s`` (the profile start; the ramp-in is inside the
    settling time) are discarded. Of what remains up to ``end_s`` (default: the last sample),
    the window is the longest whole number of common periods (:func:`common_period_s`) that
    fits, ending at the end. Its length is ``(i1 - i0) * dt`` (see the module docstring): for
    t in [0, 30] s at 1 kHz and a 5 s period, ``t[i0] = 5.001``, ``i1 = len(t)``, 25000 samples,
    25 s.

    With no frequencies (an empty sequence) only the settling time is discarded and the window
    runs from there to the end.

    Raises
    ------
    ValueError
        If the times are not strictly increasing, a frequency is not positive, or not even one
        common period fits between the end of settling and ``end_s``.
    """
    t, dt = _times(t_s)
    if not math.isfinite(settle_s) or settle_s < 0:
        raise ValueError(f"settle_s must be finite and >= 0, got {settle_s}")
    eps = 1e-6 * dt  # tolerance on time comparisons (timestamps built by adding dt drift)
    t_settled = start_s + settle_s
    i_first = int(np.searchsorted(t, t_settled - eps, side="left"))
    if end_s is None:
        i_last = t.size - 1
    else:
        i_last = int(np.searchsorted(t, end_s + eps, side="right")) - 1
    if i_first > i_last:
        raise ValueError(f"no samples between the end of settling ({t_settled:g} s) and "
                         f"the end ({t[-1] if end_s is None else end_s:g} s)")
    i1 = i_last + 1
    f = _frequencies(frequencies_hz)
    if f.size == 0:
        return i_first, i1
    period = common_period_s(f)
    edge = t[i_last] + dt
    available = edge - t[i_first]
    n = math.floor(available / period + 1e-9)
    if n < 1:
        raise ValueError(
            f"not even one common period ({period:g} s) of {f.tolist()} Hz fits after settling: "
            f"{available:g} s available from {t[i_first]:g} s to {edge:g} s")
    i0 = int(np.searchsorted(t, edge - n * period - 0.5 * dt, side="left"))
    return max(i0, i_first), i1


# --------------------------------------------------------------------------------------------
# Sine fits and tracking
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SineFit:
    r"""Least-squares fit of :math:`c + \sum_k a_k \sin(2\pi f_k t) + b_k \cos(2\pi f_k t)`.

    ``amplitude[k]`` is :math:`\sqrt{a_k^2 + b_k^2}` and ``phase_rad[k]`` is
    :math:`\operatorname{atan2}(b_k, a_k)`, the phase of the sine:
    :math:`a_k \sin\theta + b_k \cos\theta = A_k \sin(\theta + \varphi_k)`. ``offset`` is
    :math:`c` and ``residual_rms`` the RMS of the data less the fit.
    """

    amplitude: np.ndarray
    phase_rad: np.ndarray
    offset: float
    residual_rms: float


def fit_sines(t_s, x, frequencies_hz: Frequencies) -> SineFit:
    r"""Fit all the frequencies and a constant offset together by linear least squares.

    .. math:: x(t) \approx c + \sum_{k=1}^{F} a_k \sin(2\pi f_k t) + b_k \cos(2\pi f_k t)

    The phases refer to ``t = 0`` of the given time base; only differences of phases (lags)
    are meaningful across signals fitted on the same ``t_s``.

    Raises
    ------
    ValueError
        On mismatched shapes, non-finite data, fewer samples than ``2F + 1`` unknowns, or
        frequencies that cannot be told apart on these samples (rank-deficient fit).
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(x, dtype=float)
    f = _frequencies(frequencies_hz)
    if t.ndim != 1 or y.shape != t.shape:
        raise ValueError(f"t_s and x must be 1-D of the same length, got {t.shape} and {y.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ValueError("t_s or x contains non-finite values")
    n_unknowns = 2 * f.size + 1
    if t.size < n_unknowns:
        raise ValueError(f"{t.size} samples cannot fit {n_unknowns} unknowns")
    w = 2.0 * np.pi * np.outer(t, f)  # (N, F)
    A = np.empty((t.size, n_unknowns))
    A[:, 0] = 1.0
    A[:, 1::2] = np.sin(w)
    A[:, 2::2] = np.cos(w)
    coef, _, rank, _ = np.linalg.lstsq(A, y, rcond=None)
    if rank < n_unknowns:
        raise ValueError(f"frequencies {f.tolist()} Hz cannot be separated on these samples "
                         f"(rank {rank} < {n_unknowns})")
    a, b = coef[1::2], coef[2::2]
    resid = y - A @ coef
    return SineFit(amplitude=np.hypot(a, b), phase_rad=np.arctan2(b, a), offset=float(coef[0]),
                   residual_rms=float(np.sqrt(np.mean(resid**2))))


def wrap_deg(angle_deg):
    """Wrap an angle (or array of angles) in degrees to ``(-180, 180]``."""
    return 180.0 - np.mod(180.0 - np.asarray(angle_deg, dtype=float), 360.0)


def axis_tracking(t_s, command, response, frequencies_hz: Frequencies, settle_s: float = 5.0,
                  start_s: float = 0.0, end_s: float | None = None, scale: float = 1.0) -> dict:
    r"""Tracking of one axis over the analysis window (:func:`analysis_window`).

    Command and response are each fitted with :func:`fit_sines` (all frequencies and a constant
    together). For each frequency :math:`f_k`:

    .. math::

        r_k = \frac{|R_k|}{|C_k|}, \qquad e_k = 1 - r_k, \qquad
        \mathrm{lag}_k = \operatorname{wrap}(\varphi^C_k - \varphi^R_k)

    with the lag in degrees in ``(-180, 180]``, positive when the response lags. ``e_k`` is
    the paper's "offset" (amplitude error). An excitation absent from the command (fitted
    amplitude below 1e-9 of the command's peak, e.g. an axis that is not driven) gives NaN for
    its ratio, error and lag.

    Returns
    -------
    dict
        JSON-ready: ``amplitude_error``, ``amplitude_ratio``, ``phase_lag_deg`` (lists per
        frequency); ``rms_error`` and ``peak_error`` (RMS and max of
        :math:`|response - command|` over the window, times ``scale``);
        ``command_amplitude`` and ``response_amplitude`` (lists, times ``scale``);
        ``frequencies_hz``; ``window_s`` (``[t[i0], t[i1-1] + dt]``) and ``samples``.
    """
    t, dt = _times(t_s)
    c = np.asarray(command, dtype=float)
    r = np.asarray(response, dtype=float)
    if c.shape != t.shape or r.shape != t.shape:
        raise ValueError(f"command {c.shape} and response {r.shape} must match t_s {t.shape}")
    f = _frequencies(frequencies_hz)
    if f.size == 0:
        raise ValueError("axis_tracking needs the excitation frequencies")
    i0, i1 = analysis_window(t, f, settle_s=settle_s, start_s=start_s, end_s=end_s)
    tw, cw, rw = t[i0:i1], c[i0:i1], r[i0:i1]
    fc = fit_sines(tw, cw, f)
    fr = fit_sines(tw, rw, f)
    absent = fc.amplitude <= _ABSENT_REL * float(np.max(np.abs(cw)))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(absent, np.nan, fr.amplitude / np.where(absent, 1.0, fc.amplitude))
    lag = np.where(absent, np.nan, wrap_deg(np.degrees(fc.phase_rad - fr.phase_rad)))
    err = rw - cw
    return {
        "frequencies_hz": f.tolist(),
        "amplitude_error": (1.0 - ratio).tolist(),
        "amplitude_ratio": ratio.tolist(),
        "phase_lag_deg": lag.tolist(),
        "rms_error": float(np.sqrt(np.mean(err**2))) * scale,
        "peak_error": float(np.max(np.abs(err))) * scale,
        "command_amplitude": (fc.amplitude * scale).tolist(),
        "response_amplitude": (fr.amplitude * scale).tolist(),
        "window_s": [float(tw[0]), float(tw[-1] + dt)],
        "samples": int(i1 - i0),
    }


def leg_tracking(t_s, y_d, y_m, frequencies_hz: Frequencies = (), settle_s: float = 5.0,
                 start_s: float = 0.0, end_s: float | None = None) -> dict:
    r"""Leg-space tracking error :math:`y_m - y_d` (measured less desired leg length, m).

    The window is :func:`analysis_window` with the same arguments: whole common periods when
    frequencies are given, only the settling time discarded when they are not.

    Returns
    -------
    dict
        ``rms_error_m`` and ``peak_error_m`` (lists, one per leg), ``overall_rms_error_m`` (RMS
        over every leg and sample) and ``overall_peak_error_m`` (largest of any leg), in m;
        ``window_s`` and ``samples``.
    """
    t, dt = _times(t_s)
    yd = np.asarray(y_d, dtype=float)
    ym = np.asarray(y_m, dtype=float)
    if yd.ndim == 1 and ym.ndim == 1:
        yd, ym = yd[:, None], ym[:, None]
    if yd.shape != ym.shape or yd.ndim != 2 or yd.shape[0] != t.size:
        raise ValueError(f"y_d {yd.shape} and y_m {ym.shape} must be (N, legs) with N = {t.size}")
    i0, i1 = analysis_window(t, frequencies_hz, settle_s=settle_s, start_s=start_s, end_s=end_s)
    e = ym[i0:i1] - yd[i0:i1]
    if not np.all(np.isfinite(e)):
        raise ValueError("leg lengths contain non-finite values in the window")
    return {
        "rms_error_m": np.sqrt(np.mean(e**2, axis=0)).tolist(),
        "peak_error_m": np.max(np.abs(e), axis=0).tolist(),
        "overall_rms_error_m": float(np.sqrt(np.mean(e**2))),
        "overall_peak_error_m": float(np.max(np.abs(e))),
        "window_s": [float(t[i0]), float(t[i1 - 1] + dt)],
        "samples": int(i1 - i0),
    }


# --------------------------------------------------------------------------------------------
# Valve commands
# --------------------------------------------------------------------------------------------


def _valves(valve_v) -> np.ndarray:
    v = np.asarray(valve_v, dtype=float)
    if v.ndim == 1:
        v = v[:, None]
    if v.ndim != 2 or v.shape[0] == 0:
        raise ValueError(f"valve_v must be (N, valves) with N > 0, got shape {v.shape}")
    return v


def chattering(t_s, valve_v, cutoff_hz: float = 20.0, start_s: float | None = None) -> dict:
    r"""Chattering of each valve command: its RMS above ``cutoff_hz`` and its total variation.

    Method: FFT, one-sided, bins above ``cutoff_hz`` (strictly). Over the window (samples with
    ``t >= start_s``; all samples when ``start_s`` is None) each valve's command has its mean
    removed, :math:`X_k = \mathrm{rfft}(x)`, and by Parseval

    .. math:: \mathrm{RMS}_{>f_c} = \frac{1}{N}\sqrt{\sum_{k:\, f_k > f_c} w_k |X_k|^2}

    with :math:`w_k = 2` for the one-sided bins and 1 for the Nyquist bin (N even). No taper is
    applied: a window that is not a whole number of periods of the low-frequency command leaks
    into the high bins, roughly :math:`h / (\pi \sqrt{2 f_c T})` for a mismatch ``h`` between
    the first and last sample over a window of ``T`` s.

    The total variation per second is :math:`\sum_i |x_{i+1} - x_i| / (t_{N-1} - t_0)` in V/s.

    Returns
    -------
    dict
        ``rms_above`` (V, list per valve), ``mean_rms_above`` (V, mean over the valves: the
        runner's ``chattering_v_rms_above_20hz``), ``total_variation_per_s`` (V/s, list per
        valve), ``cutoff_hz``, ``method``, ``window_s`` and ``samples``.

    Raises
    ------
    ValueError
        If the window holds fewer than 4 samples or the cutoff is not below the Nyquist
        frequency (no bin would be counted and the figure would read as "no chattering").
    """
    t, dt = _times(t_s)
    v = _valves(valve_v)
    if v.shape[0] != t.size:
        raise ValueError(f"valve_v has {v.shape[0]} samples, t_s has {t.size}")
    i0 = 0 if start_s is None else int(np.searchsorted(t, start_s - 1e-6 * dt, side="left"))
    tw, x = t[i0:], v[i0:]
    n = tw.size
    if n < 4:
        raise ValueError(f"chattering needs at least 4 samples in the window, got {n}")
    if not np.all(np.isfinite(x)):
        raise ValueError("valve_v contains non-finite values in the window")
    # Bin k is at k / (n dt) Hz. It counts when strictly above the cutoff; the 1e-6 of a bin
    # keeps a bin that sits on the cutoff (up to rounding of dt) out.
    k = np.arange(n // 2 + 1)
    above = k > cutoff_hz * n * dt + 1e-6
    if not math.isfinite(cutoff_hz) or cutoff_hz < 0 or not above.any():
        raise ValueError(f"cutoff_hz {cutoff_hz} must be in [0, Nyquist = {0.5 / dt:g} Hz)")
    x = x - x.mean(axis=0)
    X = np.fft.rfft(x, axis=0)
    weight = np.where(above, 2.0, 0.0)
    if n % 2 == 0 and above[-1]:
        weight[-1] = 1.0  # the Nyquist bin has no mirror image
    power = (weight[:, None] * np.abs(X) ** 2).sum(axis=0)
    rms_above = np.sqrt(power) / n
    duration = tw[-1] - tw[0]
    tv = np.abs(np.diff(x, axis=0)).sum(axis=0) / duration
    return {
        "rms_above": rms_above.tolist(),
        "mean_rms_above": float(np.mean(rms_above)),
        "total_variation_per_s": tv.tolist(),
        "cutoff_hz": float(cutoff_hz),
        "method": f"FFT, one-sided, bins above {cutoff_hz:g} Hz",
        "window_s": [float(tw[0]), float(tw[-1] + dt)],
        "samples": int(n),
    }


def saturated_fraction(valve_v, lo, hi, tol: float = 0.0) -> float:
    """Fraction of samples (rows) in which any valve is at a rail: ``v <= lo + tol`` or
    ``v >= hi - tol``. ``lo`` and ``hi`` are scalars or per-valve arrays (V)."""
    v = _valves(valve_v)
    lo_a = np.broadcast_to(np.asarray(lo, dtype=float), v.shape[1:])
    hi_a = np.broadcast_to(np.asarray(hi, dtype=float), v.shape[1:])
    if tol < 0 or np.any(lo_a + tol >= hi_a - tol):
        raise ValueError(f"need tol >= 0 and lo + tol < hi - tol, got lo={lo}, hi={hi}, tol={tol}")
    at_rail = (v <= lo_a + tol) | (v >= hi_a - tol)
    return float(np.mean(np.any(at_rail, axis=1)))


# --------------------------------------------------------------------------------------------
# Plot
# --------------------------------------------------------------------------------------------


def plot_tracking(path, t_s, commands: Mapping[str, np.ndarray],
                  responses: Mapping[str, np.ndarray], units: Mapping[str, str],
                  title: str) -> Path:
    """Write a PNG with one subplot per axis, command against response (the paper's Figs. 6-9).

    Time in s on x, ``"<axis> [<unit>]"`` on y, a legend in each subplot, tight layout. Uses
    matplotlib's Agg canvas directly (imported here, not at module import), so it works headless
    and leaves the caller's pyplot backend alone. Returns ``Path(path)``.
    """
    Figure, FigureCanvasAgg = require_matplotlib("plotting a run")

    t = np.asarray(t_s, dtype=float)
    names = list(commands)
    if not names:
        raise ValueError("plot_tracking needs at least one axis")
    for name in names:
        if name not in responses:
            raise ValueError(f"no response for axis {name!r}")
        if name not in units:
            raise ValueError(f"no unit for axis {name!r}")
        if np.shape(commands[name]) != t.shape or np.shape(responses[name]) != t.shape:
            raise ValueError(f"axis {name!r}: command and response must match t_s {t.shape}")
    fig = Figure(figsize=(8.0, 2.4 * len(names) + 0.6), dpi=120)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    for ax, name in zip(axes, names):
        ax.plot(t, commands[name], label="command", color="tab:blue", linewidth=1.2)
        ax.plot(t, responses[name], label="response", color="tab:red", linewidth=1.2,
                linestyle="--")
        ax.set_ylabel(f"{name} [{units[name]}]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, format="png")
    return out


def run_tracking_summary(name: str, excited_axes: dict, t_s, pose_cmd, pose_meas, end_s: float,
                         completed: bool) -> dict:
    """The tracking summary of a profile run by the daemon (``stewartctl run``): per excited
    axis (``{axis: frequencies_hz}``), amplitude error, phase lag and RMS error of the measured
    pose (FK of the legs) against the command, in m or deg."""
    from stewartd.rig.workspace import AXES

    out: dict[str, Any] = {"scenario": name, "completed": bool(completed), "axes": {}}
    for axis, freqs in excited_axes.items():
        a = AXES.index(axis)
        scale = 57.29577951308232 if a >= 3 else 1.0
        try:
            m = axis_tracking(t_s, pose_cmd[:, a], pose_meas[:, a], freqs, end_s=end_s, scale=scale)
        except ValueError as err:
            out["note"] = str(err)
            break
        out["axes"][axis] = {"frequencies_hz": list(freqs), "amplitude_error": m["amplitude_error"],
                             "phase_lag_deg": m["phase_lag_deg"], "rms_error": m["rms_error"],
                             "unit": "deg" if a >= 3 else "m"}
    return out
