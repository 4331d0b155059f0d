"""Motion-system characterisation (AGARD-AR-144, FAA Part 60): the test plan and the figures.

Pure measurement: signals in, figures out; the runs themselves are
``stewartd.runtime.characterise``'s. Every signal is in SI (m, rad) and per degree of freedom
(DOF: surge, sway, heave, roll, pitch, yaw); the response is the platform's true pose.

- **Excursion limits** per DOF: position from ``pose_limits``; velocity and acceleration from
  the legs' (``workspace.max_leg_speed_m_s``, ``max_leg_accel_m_s2``) through the Jacobian at
  neutral: the DOF's rate at which its busiest leg reaches its own limit, and the velocity
  the pump can feed (``flow_limited_velocity``); what each DOF actually reaches is measured.
- **Describing function**: a sinusoid per frequency (third-octave steps, 0.1 to 20 Hz) at a
  level (a fraction) of the DOF's excursion, capped where velocity or acceleration would
  exceed the same fraction of their limits (``test_amplitude``); the fundamental of command
  and response by least squares over whole periods (``fundamental``), their ratio and phase.
  The -3 dB and -90 deg frequencies are the first crossings, interpolated in log frequency;
  none inside the tested range is reported as None, with the range.
- **Linearity**: the fundamental's gain at 0.5 Hz from 1 % to 100 % of the excursion (capped
  as above). **Acceleration noise**: the RMS of the response's acceleration less its
  fundamental, over the fundamental's RMS. **Parasitic motion**: the undriven DOFs' RMS
  acceleration over the driven one's fundamental (their positions too). **Hysteresis**: a slow
  small triangle; the gap between the rising and the falling response at the centre, over the
  triangle's peak-to-peak, the tracking delay taken out. **Dynamic threshold**: the time from a
  small acceleration step to 63 % of it in the response (held 20 ms, 25 ms averaged). **Repeatability**: the spread of the end pose over repeated moves.
  **Leg balance**: the RMS leg-length error of each leg during a heave sine, and their spread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stewartd.rig.workspace import AXES

DOFS = AXES
#: the -3 dB ratio
MINUS_3DB = 10 ** (-3 / 20)


def third_octaves(lo_hz: float = 0.1, hi_hz: float = 20.0) -> list[float]:
    """Preferred third-octave frequencies (10^(k/10), rounded to 3 figures) in [lo, hi]."""
    out = []
    for k in range(-30, 31):
        f = float(f"{10 ** (k / 10):.3g}")
        if lo_hz * (1 - 1e-9) <= f <= hi_hz * (1 + 1e-9):
            out.append(f)
    return out


QUICK_FREQUENCIES_HZ = (0.5, 1.0, 2.0, 3.15, 5.0, 8.0, 12.5)


@dataclass(frozen=True)
class DofLimits:
    """The excursion limits of one DOF (m, m/s, m/s^2 or rad, rad/s, rad/s^2)."""

    position: float
    velocity: float
    acceleration: float


def dof_limits(rig) -> dict[str, DofLimits]:
    """Per DOF: ``pose_limits``; the acceleration at which the busiest leg reaches its limit
    (J at neutral; J_dot, zero at rest, is left out); and the velocity at which the busiest leg
    reaches its speed limit or the legs together ask the pump for more than it delivers, the
    lower (``flow_limited_velocity``)."""
    from stewartd.rig.kinematics import jacobian

    J = jacobian(rig, np.zeros(6))
    pos = rig.pose_limits.as_array()
    v_leg, a_leg = rig.workspace.max_leg_speed_m_s, rig.workspace.max_leg_accel_m_s2
    out = {}
    for k, dof in enumerate(DOFS):
        worst = float(np.abs(J[:, k]).max())
        v = min(v_leg / worst, flow_limited_velocity(rig, J[:, k]))
        out[dof] = DofLimits(float(pos[k]), v, a_leg / worst)
    return out


def flow_limited_velocity(rig, column: np.ndarray) -> float:
    """The peak DOF velocity of a sinusoid whose mean oil demand over a half period, every leg
    taking its piston area's flow (the larger side: conservative), is the pump's delivery:
    ``(pi / 2) Q / (A_p sum |J_i|)``. The accumulator covers what the peak asks above the mean
    (on the motion bed heave: 0.086 m/s; the legs' own limit allows 0.18)."""
    h = rig.hydraulics
    return (math.pi / 2) * h.pump_flow_m3_s / (h.piston_area_m2 * float(np.abs(column).sum()))


def test_amplitude(limits: DofLimits, level: float, frequency_hz: float) -> float:
    """The amplitude of a sinusoid at ``level`` of the excursion, capped so that its peak
    velocity and acceleration stay within ``level`` of theirs."""
    w = 2 * math.pi * frequency_hz
    return level * min(limits.position, limits.velocity / w, limits.acceleration / w**2)


def fundamental(t_s: np.ndarray, x: np.ndarray, frequency_hz: float) -> complex:
    """The fundamental of ``x`` at ``frequency_hz`` by least squares (with an offset), as a
    complex amplitude: ``x ~ Re(c e^{i w t})``, so ``|c|`` is its amplitude and ``angle(c)``
    its phase."""
    w = 2 * math.pi * frequency_hz
    A = np.column_stack([np.cos(w * t_s), np.sin(w * t_s), np.ones_like(t_s)])
    (a, b, _), *_ = np.linalg.lstsq(A, x, rcond=None)
    return complex(a, -b)  # a cos + b sin = Re((a - i b) e^{i w t})


def response_point(t_s, command, response, frequency_hz) -> tuple[float, float]:
    """(amplitude ratio, phase in degrees: negative is a lag) of response against command."""
    c_in = fundamental(t_s, command, frequency_hz)
    c_out = fundamental(t_s, response, frequency_hz)
    if abs(c_in) == 0.0:
        return math.nan, math.nan
    h = c_out / c_in
    return abs(h), math.degrees(math.atan2(h.imag, h.real))


def unwrap_deg(phase_deg) -> list[float]:
    """Phases made continuous across frequency, starting within (-180, 180]."""
    return [float(p) for p in np.degrees(np.unwrap(np.radians(np.asarray(phase_deg, dtype=float))))]


def crossing(freqs_hz, values, threshold: float) -> float | None:
    """The first frequency where ``values`` falls below ``threshold``, interpolated linearly in
    log frequency; None when it never does in the range (or starts below: then the first
    frequency is reported as is, the crossing lies below the range)."""
    f = np.asarray(freqs_hz, dtype=float)
    v = np.asarray(values, dtype=float)
    for k in range(len(f)):
        if not v[k] >= threshold:  # NaN counts as a crossing
            if k == 0 or not math.isfinite(v[k]):
                return float(f[k])
            x0, x1 = math.log(f[k - 1]), math.log(f[k])
            frac = (v[k - 1] - threshold) / (v[k - 1] - v[k])
            return float(math.exp(x0 + frac * (x1 - x0)))
    return None


def interpolate_log(freqs_hz, values, at_hz: float) -> float | None:
    """``values`` at ``at_hz``, linear in log frequency; None outside the tested range."""
    f = np.asarray(freqs_hz, dtype=float)
    if not (f[0] <= at_hz <= f[-1]):
        return None
    return float(np.interp(math.log(at_hz), np.log(f), np.asarray(values, dtype=float)))


def describing_function_figures(freqs_hz, ratios, phases_deg) -> dict:
    """The figures of one describing function: the -3 dB and -90 deg frequencies, the phase at
    1 Hz (deg, negative: lag), with the tested range."""
    ph = unwrap_deg(phases_deg)
    return {
        "frequencies_hz": [float(f) for f in freqs_hz],
        "amplitude_ratio": [float(r) for r in ratios],
        "phase_deg": ph,
        "bandwidth_minus_3db_hz": crossing(freqs_hz, ratios, MINUS_3DB),
        "minus_90deg_hz": crossing(freqs_hz, ph, -90.0),
        "phase_at_1hz_deg": interpolate_log(freqs_hz, ph, 1.0),
        "tested_range_hz": [float(freqs_hz[0]), float(freqs_hz[-1])],
    }


def acceleration(t_s: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """Acceleration from a rate signal, by central differences."""
    return np.gradient(rate, t_s, axis=0)


def noise_ratio(t_s, acc, frequency_hz) -> float:
    """AGARD's acceleration noise: RMS of the acceleration less its fundamental, over the
    fundamental's RMS."""
    c = fundamental(t_s, acc, frequency_hz)
    w = 2 * math.pi * frequency_hz
    fit = (c * np.exp(1j * w * t_s)).real
    resid = acc - fit - np.mean(acc - fit)
    fund_rms = abs(c) / math.sqrt(2)
    return float(np.sqrt(np.mean(resid**2)) / fund_rms) if fund_rms > 0 else math.nan


def parasitic(t_s, acc6: np.ndarray, pose6: np.ndarray, driven: int, frequency_hz: float) -> dict:
    """Undriven DOFs' RMS acceleration over the driven DOF's fundamental acceleration RMS, and
    their peak position excursion (m or rad)."""
    c = fundamental(t_s, acc6[:, driven], frequency_hz)
    ref = abs(c) / math.sqrt(2)
    out = {}
    for k, dof in enumerate(DOFS):
        if k == driven:
            continue
        a = acc6[:, k] - acc6[:, k].mean()
        out[dof] = {"acceleration_ratio": float(np.sqrt(np.mean(a**2)) / ref) if ref > 0 else math.nan,
                    "peak_position": float(np.abs(pose6[:, k]).max())}
    return out


def delay_samples(command: np.ndarray, response: np.ndarray, max_shift: int) -> int:
    """The lag (samples, >= 0) at which ``response`` best matches ``command`` (least squares)."""
    best, best_err = 0, math.inf
    for d in range(max_shift + 1):
        a, b = command[:len(command) - d], response[d:]
        err = float(np.mean((a - b) ** 2))
        if err < best_err:
            best, best_err = d, err
    return best


def hysteresis(command: np.ndarray, response: np.ndarray, max_shift: int = 0) -> float | None:
    """The gap between the rising and the falling response where the command crosses its
    centre, over the command's peak-to-peak (a triangle's; None without both crossings). The
    tracking delay is taken out first (``delay_samples`` up to ``max_shift``): a lag alone
    opens a gap of 4 delay / period on a triangle, which is not hysteresis."""
    if max_shift:
        shift = delay_samples(command, response, max_shift)
        if shift:
            command, response = command[:len(command) - shift], response[shift:]
    centre = 0.5 * (command.max() + command.min())
    span = command.max() - command.min()
    d = np.diff(command)
    ups: list[float] = []
    downs: list[float] = []
    for k in range(1, len(command)):
        if (command[k - 1] - centre) * (command[k] - centre) <= 0 and command[k] != command[k - 1]:
            frac = (centre - command[k - 1]) / (command[k] - command[k - 1])
            value = response[k - 1] + frac * (response[k] - response[k - 1])
            (ups if d[k - 1] > 0 else downs).append(value)
    if not ups or not downs or span <= 0:
        return None
    return float(abs(np.mean(ups) - np.mean(downs)) / span)


def time_to_fraction(t_s, signal, target: float, fraction: float = 0.63, hold_s: float = 0.02) -> float | None:
    """The first time ``signal`` reaches ``fraction`` of ``target`` (from t = 0) and stays there
    for ``hold_s`` (a noise spike is not a response)."""
    s = np.asarray(signal) * math.copysign(1.0, target)
    above = s >= fraction * abs(target)
    dt = float(t_s[1] - t_s[0]) if len(t_s) > 1 else 1.0
    n = max(1, int(round(hold_s / dt)))
    for k in np.flatnonzero(above):
        if above[k:k + n].all() and k + n <= len(above):
            return float(t_s[k])
    return None


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1:
        return x
    kernel = np.ones(n) / n
    return np.apply_along_axis(lambda c: np.convolve(c, kernel, mode="same"), 0, x)
