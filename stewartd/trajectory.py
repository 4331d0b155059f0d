"""Motion profiles and the leg-space trajectories the controllers follow.

A :class:`Profile` is a pose ``q(t) = [u, v, w, alpha, beta, gamma]`` relative to neutral (m, rad)
on ``0 <= t <= duration_s``, with analytic rates and accelerations. :func:`sample` turns one into
a :class:`LegTrajectory` at the loop rate, through inverse kinematics and the Jacobian
(PAPER-NOTES sections 1 and 2):

.. math::

    y_d = y(q), \\qquad \\dot y_d = J(q)\\, \\dot q, \\qquad
    \\ddot y_d = J(q)\\, \\ddot q + \\dot J(q, \\dot q)\\, \\dot q

and :func:`check_trajectory` refuses it, naming the first time and the limit broken, unless
every sample is inside the workspace (legs with margin, axis limits, conditioning) and every leg
speed and acceleration is inside ``workspace.max_leg_speed_m_s`` and ``max_leg_accel_m_s2``.

Profiles: :class:`SineProfile` (sums of sines per axis, the paper's test signal),
:class:`StepProfile` (a C2 smoothed step), :class:`CsvProfile` (playback of timed poses through a
cubic spline) and :class:`Ramped` (any profile faded in and out, so it starts and ends at rest).
:meth:`Profile.evaluate` holds the end values with zero rate outside ``[0, duration_s]``.

Pure mathematics: no clock, no logging; the only I/O is :meth:`CsvProfile.from_file`.
SI throughout; degrees appear only in CSV column names ending in ``_deg`` and in the
``paper_*`` constructors, converted once.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Mapping

import numpy as np
from scipy.interpolate import CubicSpline

from stewartd.errors import StewartdError
from stewartd.geometry import (
    rotation_derivative_entries,
    rotation_entries,
    rotation_hessian_entries,
)
from stewartd.kinematics import inverse_many, jacobian_many
from stewartd.workspace import AXES, _ANGULAR, check_poses

if TYPE_CHECKING:
    from stewartd.config import RigConfig

__all__ = [
    "AXES", "CsvProfile", "LegTrajectory", "Profile", "Ramped", "SineProfile", "StepProfile",
    "TrajectoryError", "TrajectoryFileError", "TrajectoryRefused", "check_trajectory", "sample",
    "smoothstep",
]


# ---------------------------------------------------------------------------------------------
# Errors


class TrajectoryError(StewartdError, ValueError):
    """Raised when a profile cannot be built from its arguments (bad axis name, non-finite
    number, a ramp longer than half the profile, times that do not increase ...)."""


class TrajectoryFileError(TrajectoryError):
    """Raised by :meth:`CsvProfile.from_file` when a profile file cannot be read or a row is bad.

    The message is ``f"{path}:{line}: {reason}"`` with ``line`` 1-based (the header is line 1);
    ``path``, ``line`` and ``reason`` are also attributes.
    """

    def __init__(self, path: str | Path, line: int, reason: str):
        self.path = str(path)
        self.line = int(line)
        self.reason = reason
        super().__init__(f"{self.path}:{self.line}: {reason}")


class TrajectoryRefused(TrajectoryError):
    """Raised by :func:`check_trajectory` at the first sample that breaks a limit.

    Attributes: ``time_s`` (the sample's time), ``index`` (the sample's index), ``kind``
    (``"workspace"``, ``"speed"`` or ``"acceleration"``), ``what`` (``"leg 3"``, ``"roll"``,
    ``"condition number of J"`` or ``"pose"``), ``limit`` (the limit as text with its unit),
    ``value`` (SI: the leg length in m, the axis value in m or rad, the condition number, or the
    magnitude of the leg speed in m/s or acceleration in m/s^2), and ``details`` (every limit
    the sample breaks, one sentence each; the message names the first).
    """

    def __init__(self, time_s: float, index: int, kind: str, what: str, limit: str,
                 value: float, reason: str, details: tuple[str, ...] = ()):
        self.time_s = float(time_s)
        self.index = int(index)
        self.kind = kind
        self.what = what
        self.limit = limit
        self.value = float(value)
        self.reason = reason
        self.details = details or (reason,)
        super().__init__(f"profile refused at t = {self.time_s:.3f} s: {reason}")


# ---------------------------------------------------------------------------------------------
# Shared pieces


def smoothstep(s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The quintic smoothstep ``S(s) = 10 s^3 - 15 s^4 + 6 s^5`` on ``s`` clipped to [0, 1], with
    ``dS/ds`` and ``d2S/ds2``.

    ``S(0) = 0``, ``S(1) = 1``, and both derivatives vanish at both ends, so a clipped smoothstep
    is C2 (its third derivative jumps at the ends). The derivatives are exactly 0.0 outside
    (0, 1) and at the ends, and ``0 <= S <= 1`` holds exactly (rounding included).
    """
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    s2 = s * s
    # Near s = 1 the polynomial can round to 1 + 1e-15: clip, so that a window never exceeds 1.
    value = np.minimum(s2 * s * (10.0 + s * (-15.0 + 6.0 * s)), 1.0)
    d1 = 30.0 * s2 * (1.0 - s) ** 2
    d2 = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s)
    return value, d1, d2


def _axis_index(axis: str) -> int:
    try:
        return AXES.index(axis)
    except ValueError:
        raise TrajectoryError(f"unknown axis {axis!r}: expected one of {', '.join(AXES)}") from None


def _positive(name: str, value) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise TrajectoryError(f"{name} must be a finite positive number, got {value!r}")
    return value


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.flags.writeable = False
    return a


# ---------------------------------------------------------------------------------------------
# Profiles


class Profile(ABC):
    """A pose profile on ``0 <= t <= duration_s``.

    Subclasses implement :meth:`_evaluate` for times inside the interval; :meth:`evaluate` clamps
    and holds the end values (with zero rate and acceleration) outside it.
    """

    _duration_s: float

    @property
    def duration_s(self) -> float:
        """Length of the profile in s."""
        return self._duration_s

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pose (N, 6), pose rate (N, 6) and pose acceleration (N, 6) at times ``t`` (N,) in s
        (a scalar counts as N = 1). Before 0 the pose is held at its start value and after
        ``duration_s`` at its end value, with zero rate and acceleration; non-finite times are
        refused."""
        t = np.asarray(t, dtype=float)
        if t.ndim == 0:
            t = t.reshape(1)
        if t.ndim != 1:
            raise TrajectoryError(f"times must be a 1-D array, got shape {t.shape}")
        if not np.isfinite(t).all():
            raise TrajectoryError("times must be finite")
        T = self._duration_s
        tc = np.clip(t, 0.0, T)
        pose, rate, accel = self._evaluate(tc)
        outside = (t < 0.0) | (t > T)
        if outside.any():
            rate[outside] = 0.0
            accel[outside] = 0.0
        return pose, rate, accel

    @abstractmethod
    def _evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pose, rate and acceleration (N, 6) each, new arrays, at ``0 <= t <= duration_s``."""


class SineProfile(Profile):
    """Per axis a sum of sines:

    .. math::

        q_a(t) = \\sum_k A_{a,k} \\sin(2 \\pi f_{a,k} t + \\phi_{a,k})

    ``axes`` maps an axis name (:data:`~stewartd.workspace.AXES`) to ``(amplitudes,
    frequencies_hz, phases_rad)``, three sequences of one length (or three numbers). Amplitudes
    are SI: m for surge, sway and heave, rad for roll, pitch and yaw. Axes not named stay at 0.
    Rates and accelerations are the analytic derivatives.
    """

    def __init__(self, axes: Mapping[str, tuple], duration_s: float):
        self._duration_s = _positive("duration_s", duration_s)
        self._terms: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for axis, spec in axes.items():
            a = _axis_index(axis)
            try:
                amps, freqs, phases = spec
            except (TypeError, ValueError):
                raise TrajectoryError(f"{axis}: expected (amplitudes, frequencies_hz, "
                                      f"phases_rad), got {spec!r}") from None
            arrays = [np.atleast_1d(np.asarray(x, dtype=float)) for x in (amps, freqs, phases)]
            if any(x.ndim != 1 for x in arrays) or len({len(x) for x in arrays}) != 1:
                raise TrajectoryError(
                    f"{axis}: amplitudes, frequencies_hz and phases_rad must be three sequences "
                    f"of one length, got lengths {[x.size for x in arrays]}")
            if not all(np.isfinite(x).all() for x in arrays):
                raise TrajectoryError(f"{axis}: amplitudes, frequencies and phases must be finite")
            if (arrays[1] < 0).any():
                raise TrajectoryError(f"{axis}: frequencies must not be negative, got "
                                      f"{arrays[1].tolist()} Hz")
            self._terms[a] = tuple(_frozen(x) for x in arrays)

    @classmethod
    def paper_angular(cls, duration_s: float = 30.0) -> "SineProfile":
        """ACCEPTANCE.md ``paper-angular``: roll, pitch and yaw each
        ``sin(0.2 * 2 pi t) + 0.5 sin(0.6 * 2 pi t)`` deg, together."""
        amps = (math.radians(1.0), math.radians(0.5))
        spec = (amps, (0.2, 0.6), (0.0, 0.0))
        return cls({"roll": spec, "pitch": spec, "yaw": spec}, duration_s)

    @classmethod
    def paper_translational(cls, duration_s: float = 30.0) -> "SineProfile":
        """ACCEPTANCE.md ``paper-translational``: surge, sway and heave each
        ``0.02 (sin(0.2 * 2 pi t) + 0.5 sin(0.6 * 2 pi t))`` m, together."""
        spec = ((0.02, 0.01), (0.2, 0.6), (0.0, 0.0))
        return cls({"surge": spec, "sway": spec, "heave": spec}, duration_s)

    @property
    def axes(self) -> tuple[str, ...]:
        """The axes that move, in :data:`AXES` order."""
        return tuple(AXES[a] for a in sorted(self._terms))

    def frequencies_hz(self, axis: str) -> tuple[float, ...]:
        """The frequencies (Hz) of ``axis``'s sines, in the order given; () for an axis at rest."""
        terms = self._terms.get(_axis_index(axis))
        return () if terms is None else tuple(terms[1].tolist())

    def amplitudes(self, axis: str) -> tuple[float, ...]:
        """The amplitudes (m or rad) of ``axis``'s sines, in the order given."""
        terms = self._terms.get(_axis_index(axis))
        return () if terms is None else tuple(terms[0].tolist())

    def phases_rad(self, axis: str) -> tuple[float, ...]:
        """The phases (rad) of ``axis``'s sines, in the order given."""
        terms = self._terms.get(_axis_index(axis))
        return () if terms is None else tuple(terms[2].tolist())

    def _evaluate(self, t):
        n = len(t)
        pose, rate, accel = np.zeros((n, 6)), np.zeros((n, 6)), np.zeros((n, 6))
        for a, (amps, freqs, phases) in self._terms.items():
            omega = 2.0 * math.pi * freqs
            arg = np.outer(t, omega) + phases  # (N, K)
            s, c = np.sin(arg), np.cos(arg)
            pose[:, a] = s @ amps
            rate[:, a] = c @ (amps * omega)
            accel[:, a] = -(s @ (amps * omega * omega))
        return pose, rate, accel


class StepProfile(Profile):
    """A smoothed step of ``amplitude`` (m or rad) on one axis, starting at ``at_s`` and complete
    after ``rise_s``:

    .. math::

        q(t) = A\\, S\\!\\left(\\frac{t - t_0}{t_r}\\right), \\qquad
        S(s) = 10 s^3 - 15 s^4 + 6 s^5 \\text{ on } [0, 1]

    C2-continuous: rate and acceleration are zero before and after the rise. The step must be
    complete by ``duration_s``.
    """

    def __init__(self, axis: str, amplitude: float, at_s: float, rise_s: float, duration_s: float):
        self.axis = axis
        self._axis = _axis_index(axis)
        self.amplitude = float(amplitude)
        if not math.isfinite(self.amplitude):
            raise TrajectoryError(f"amplitude must be finite, got {amplitude!r}")
        self.at_s = float(at_s)
        if not (math.isfinite(self.at_s) and self.at_s >= 0):
            raise TrajectoryError(f"at_s must be a finite time >= 0, got {at_s!r}")
        self.rise_s = _positive("rise_s", rise_s)
        self._duration_s = _positive("duration_s", duration_s)
        if self.at_s + self.rise_s > self._duration_s:
            raise TrajectoryError(
                f"the step ends at {self.at_s + self.rise_s:g} s, after duration_s "
                f"{self._duration_s:g} s")

    def _evaluate(self, t):
        n = len(t)
        pose, rate, accel = np.zeros((n, 6)), np.zeros((n, 6)), np.zeros((n, 6))
        S, dS, ddS = smoothstep((t - self.at_s) / self.rise_s)
        A, r = self.amplitude, self.rise_s
        pose[:, self._axis] = A * S
        rate[:, self._axis] = A * dS / r
        accel[:, self._axis] = A * ddS / (r * r)
        return pose, rate, accel


def _column_units() -> dict[str, tuple[int, float]]:
    """CSV column name -> (axis index, factor to SI)."""
    units: dict[str, tuple[int, float]] = {}
    for a, name in enumerate(AXES):
        if _ANGULAR[a]:
            units[f"{name}_rad"] = (a, 1.0)
            units[f"{name}_deg"] = (a, math.pi / 180.0)
        else:
            units[f"{name}_m"] = (a, 1.0)
    return units


_CSV_COLUMNS = _column_units()
_TIME_COLUMN = "time_s"


class CsvProfile(Profile):
    """Playback of timed poses: a cubic spline through ``(times, poses)``.

    ``times`` (M,) in s, strictly increasing, M >= 2; ``poses`` (M, 6) in m and rad. The profile
    runs from the first row: its time ``t`` is ``times - times[0]`` (``start_time_s`` keeps the
    file's first time), so ``duration_s = times[-1] - times[0]``; ``times_s`` holds the shifted
    row times.

    The spline is C2 (scipy ``CubicSpline``) and **clamped**: its rate is zero at the first and
    last rows. :meth:`evaluate` holds the end poses at rest outside ``[0, duration_s]``, and a
    clamped spline makes the rate continuous there, as playback on a rig needs (it starts from and
    returns to rest). A natural spline (zero acceleration at the ends) would instead leave a
    velocity jump at both ends, which is worse for a hydraulic leg than the clamped spline's step
    in acceleration. The price: a recording that is still moving at its first or last row is bent
    to rest over its first and last interval; wrap such a file in :class:`Ramped`, or give it
    rows at rest at both ends.
    """

    def __init__(self, times, poses, source: str | None = None):
        times = np.asarray(times, dtype=float)
        poses = np.asarray(poses, dtype=float)
        where = f"{source}: " if source else ""
        if times.ndim != 1 or poses.shape != (len(times), 6):
            raise TrajectoryError(f"{where}times must be (M,) and poses (M, 6), got shapes "
                                  f"{times.shape} and {poses.shape}")
        if len(times) < 2:
            raise TrajectoryError(f"{where}playback needs at least 2 rows, got {len(times)}")
        if not (np.isfinite(times).all() and np.isfinite(poses).all()):
            bad = int(np.flatnonzero(~(np.isfinite(times) & np.isfinite(poses).all(axis=1)))[0])
            raise TrajectoryError(f"{where}row {bad} is not finite")
        steps = np.diff(times)
        if not (steps > 0).all():
            bad = int(np.flatnonzero(~(steps > 0))[0]) + 1
            raise TrajectoryError(f"{where}times must increase strictly: row {bad} at "
                                  f"{times[bad]:g} s follows {times[bad - 1]:g} s")
        self.source = source
        self.start_time_s = float(times[0])
        self.times_s = _frozen(times - times[0])
        self.poses = _frozen(poses)
        self._duration_s = float(self.times_s[-1])
        self._spline = CubicSpline(self.times_s, self.poses, axis=0, bc_type="clamped")
        self._rate = self._spline.derivative(1)
        self._accel = self._spline.derivative(2)

    @classmethod
    def from_file(cls, path: str | Path) -> "CsvProfile":
        """Read a profile file: comma-separated, a header row, then one row per sample.

        The header names the columns: ``time_s`` (required) and any of ``surge_m``, ``sway_m``,
        ``heave_m``, ``roll_deg`` or ``roll_rad``, ``pitch_deg`` or ``pitch_rad``, ``yaw_deg`` or
        ``yaw_rad``, in any order, each at most once; axes not named are 0. Blank lines are
        skipped. Raises :class:`TrajectoryFileError` (``"{path}:{line}: {reason}"``, the header
        is line 1) for an unreadable or empty file, an unknown or repeated column, a row with too
        few or too many fields, a field that is not a number or not finite, a time that does not
        increase strictly, and fewer than 2 data rows.
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as err:
            reason = getattr(err, "strerror", None) or str(err)
            raise TrajectoryFileError(path, 1, f"cannot read the file: {reason}") from None
        lines = text.splitlines()
        if not lines or not lines[0].strip():
            raise TrajectoryFileError(path, 1, "the file is empty: expected a header row such "
                                               "as time_s,surge_m,...,roll_deg,...")
        header = [name.strip() for name in lines[0].split(",")]
        columns: list[tuple[int, float]] = []  # (axis or -1 for time, factor to SI)
        seen: dict[int, str] = {}
        for k, name in enumerate(header, start=1):
            if name == _TIME_COLUMN:
                slot = (-1, 1.0)
            elif name in _CSV_COLUMNS:
                slot = _CSV_COLUMNS[name]
            else:
                raise TrajectoryFileError(path, 1, _unknown_column(name, k))
            if slot[0] in seen:
                raise TrajectoryFileError(
                    path, 1, f"column {k} {name!r} repeats {seen[slot[0]]!r}: each axis once")
            seen[slot[0]] = name
            columns.append(slot)
        if -1 not in seen:
            raise TrajectoryFileError(path, 1, f"no {_TIME_COLUMN} column in the header")
        width = len(header)
        times: list[float] = []
        rows: list[np.ndarray] = []
        last_line = 1
        for line_no, line in enumerate(lines[1:], start=2):
            if not line.strip():
                continue
            fields = line.split(",")
            if len(fields) < width:
                raise TrajectoryFileError(
                    path, line_no, f"missing column: {len(fields)} field(s), the header has "
                                   f"{width} ({', '.join(header)}); no value for "
                                   f"{header[len(fields)]}")
            if len(fields) > width:
                raise TrajectoryFileError(
                    path, line_no, f"too many fields: {len(fields)}, the header has {width} "
                                   f"({', '.join(header)})")
            pose = np.zeros(6)
            t = math.nan
            for name, (axis, factor), field in zip(header, columns, fields):
                text_value = field.strip()
                try:
                    value = float(text_value)
                except ValueError:
                    raise TrajectoryFileError(
                        path, line_no, f"{name}: {text_value!r} is not a number") from None
                if not math.isfinite(value):
                    raise TrajectoryFileError(
                        path, line_no, f"{name}: {text_value!r} is not finite")
                if axis < 0:
                    t = value
                else:
                    pose[axis] = value * factor
            if times and not t > times[-1]:
                how = "repeats" if t == times[-1] else "goes back from"
                raise TrajectoryFileError(
                    path, line_no, f"{_TIME_COLUMN} {t:g} s {how} {times[-1]:g} s on line "
                                   f"{last_line}: times must increase strictly")
            times.append(t)
            rows.append(pose)
            last_line = line_no
        if len(times) < 2:
            raise TrajectoryFileError(
                path, last_line, f"{len(times)} data row(s): playback needs at least 2")
        return cls(np.array(times), np.array(rows), source=str(path))

    def _evaluate(self, t):
        return self._spline(t), self._rate(t), self._accel(t)


def _unknown_column(name: str, k: int) -> str:
    stem = name.rsplit("_", 1)[0] if "_" in name else name
    known = ", ".join([_TIME_COLUMN, *_CSV_COLUMNS])
    if stem in AXES:
        a = AXES.index(stem)
        hint = (f"{stem} is an angle: use {stem}_deg or {stem}_rad" if _ANGULAR[a]
                else f"{stem} is a translation: use {stem}_m")
        return f"unknown column {k} {name!r}: {hint}"
    if stem == "time":
        return f"unknown column {k} {name!r}: the time column is {_TIME_COLUMN} (seconds)"
    return f"unknown column {k} {name!r}: expected {known}"


class Ramped(Profile):
    """``profile`` faded in over the first ``ramp_s`` and out over the last ``ramp_s``:

    .. math::

        q_r(t) = w(t)\\, q(t), \\qquad
        w(t) = S\\!\\left(\\frac{t}{t_r}\\right) S\\!\\left(\\frac{T - t}{t_r}\\right)

        \\dot q_r = \\dot w q + w \\dot q, \\qquad
        \\ddot q_r = \\ddot w q + 2 \\dot w \\dot q + w \\ddot q

    with ``S`` the quintic :func:`smoothstep` and ``T = duration_s`` (the wrapped profile's).
    ``w`` and its first two derivatives are zero at both ends, so pose, rate and acceleration
    start and end at exactly zero (the neutral pose at rest); between the ramps ``w = 1`` and the
    profile is unchanged. ``ramp_s`` must not exceed half the duration.
    """

    def __init__(self, profile: Profile, ramp_s: float):
        self.profile = profile
        self.ramp_s = _positive("ramp_s", ramp_s)
        self._duration_s = profile.duration_s
        if 2.0 * self.ramp_s > self._duration_s:
            raise TrajectoryError(f"ramp_s {self.ramp_s:g} s is more than half the profile's "
                                  f"duration {self._duration_s:g} s")

    @classmethod
    def for_rig(cls, rig: "RigConfig", profile: Profile) -> "Ramped":
        """``profile`` with the rig's ``trajectory.ramp_s``."""
        return cls(profile, rig.trajectory.ramp_s)

    def window(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """w(t), dw/dt and d2w/dt2 at ``0 <= t <= duration_s``."""
        t = np.asarray(t, dtype=float)
        r, T = self.ramp_s, self._duration_s
        up, dup, ddup = smoothstep(t / r)
        down, ddown, dddown = smoothstep((T - t) / r)
        w = up * down
        dw = (dup * down - up * ddown) / r
        ddw = (ddup * down - 2.0 * dup * ddown + up * dddown) / (r * r)
        return w, dw, ddw

    def _evaluate(self, t):
        q, dq, ddq = self.profile.evaluate(t)
        w, dw, ddw = (x[:, None] for x in self.window(t))
        return w * q, dw * q + w * dq, ddw * q + 2.0 * dw * dq + w * ddq


# ---------------------------------------------------------------------------------------------
# Leg space


@dataclass(frozen=True)
class LegTrajectory:
    """A profile sampled at the loop rate, in pose space and leg space.

    ``t_s`` (N,) s; ``pose``, ``pose_rate``, ``pose_accel`` (N, 6) in m, rad and their rates;
    ``y_d`` (N, 6) leg lengths (m), ``yd_d = J q_dot`` leg velocities (m/s), ``ydd_d = J q_ddot +
    J_dot q_dot`` leg accelerations (m/s^2). Arrays are read-only. Build with :func:`sample`.
    """

    t_s: np.ndarray
    pose: np.ndarray
    pose_rate: np.ndarray
    pose_accel: np.ndarray
    y_d: np.ndarray
    yd_d: np.ndarray
    ydd_d: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


def sample_times(duration_s: float, rate_hz: float) -> np.ndarray:
    """Times ``k / rate_hz`` from 0 up to and including ``duration_s``: the last sample is
    exactly ``duration_s`` when that is a whole number of periods (to 1e-9 of a period), else the
    first tick after it (where a profile holds its end value)."""
    duration_s = float(duration_s)
    rate_hz = _positive("rate_hz", rate_hz)
    periods = duration_s * rate_hz
    whole = round(periods)
    last = whole if abs(periods - whole) <= 1e-9 * max(1.0, periods) else math.ceil(periods)
    t = np.arange(last + 1, dtype=float) / rate_hz
    if last == whole:
        t[-1] = duration_s
    return t


def jdot_qdot_many(rig: "RigConfig", poses: np.ndarray, pose_rates: np.ndarray,
                   chunk: int = 4096) -> np.ndarray:
    """``J_dot(q, q_dot) q_dot`` (N, 6) for poses and pose rates (N, 6), vectorised.

    With ``l_i = R P_i + D - B_i``, ``n_i = l_i / y_i`` and ``l_dot_i = D_dot + R_dot P_i``:

    .. math::

        (\\dot J \\dot q)_i = \\frac{\\lVert \\dot l_i \\rVert^2 - (n_i \\cdot \\dot l_i)^2}{y_i}
            + n_i \\cdot \\sum_{j,k} H_{jk} P_i\\, \\dot\\theta_j \\dot\\theta_k

    (``n_dot . l_dot`` plus the velocity-squared part of ``R_ddot P``; ``H_jk`` the second
    derivatives of R), which is ``KinematicsSolver.jacobian_and_derivative``'s ``J_dot @ q_dot``
    for many poses at once.
    """
    solver = rig.solver
    poses = np.asarray(poses, dtype=float)
    rates = np.asarray(pose_rates, dtype=float)
    out = np.empty((len(poses), 6))
    for start in range(0, len(poses), chunk):
        q = poses[start:start + chunk]
        qd = rates[start:start + chunk]
        a, b, g = q[:, 3], q[:, 4], q[:, 5]
        trig = (np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g))
        entries = (rotation_entries(*trig) + rotation_derivative_entries(*trig)
                   + rotation_hessian_entries(*trig))
        W = np.stack(entries, axis=-1).reshape(len(q), 30, 3) @ solver.platform_m  # (n, 30, 6)
        l = W[:, :3] + solver._offset + q[:, :3, None]
        y = np.sqrt(np.einsum("nji,nji->ni", l, l))
        n = l / y[:, None, :]
        th = qd[:, 3:]
        l_dot = np.einsum("nk,nkji->nji", th, W[:, 3:12].reshape(-1, 3, 3, 6)) + qd[:, :3, None]
        wa, wb, wg = th[:, 0], th[:, 1], th[:, 2]
        weights = np.stack([wa * wa, 2 * wa * wb, 2 * wa * wg, wb * wb, 2 * wb * wg, wg * wg],
                           axis=1)  # H order: aa ab ag bb bg gg
        h = np.einsum("nm,nmji->nji", weights, W[:, 12:30].reshape(-1, 6, 3, 6))
        along = np.einsum("nji,nji->ni", n, l_dot)
        out[start:start + chunk] = (np.einsum("nji,nji->ni", n, h)
                                    + (np.einsum("nji,nji->ni", l_dot, l_dot) - along**2) / y)
    return out


def sample(rig: "RigConfig", profile: Profile, rate_hz: float | None = None) -> LegTrajectory:
    """Sample ``profile`` at ``rate_hz`` (default ``rig.loop.rate_hz``) from 0 to
    ``duration_s`` inclusive (:func:`sample_times`), with leg lengths from
    :func:`~stewartd.kinematics.inverse_many`, leg velocities ``J q_dot`` and accelerations
    ``J q_ddot + J_dot q_dot`` (:func:`jdot_qdot_many`). Fully vectorised: 30 s at 1 kHz
    (30 001 samples) takes about 70 ms (and :func:`check_trajectory` about 130 ms)."""
    rate = rig.loop.rate_hz if rate_hz is None else rate_hz
    t = sample_times(profile.duration_s, rate)
    pose, rate_q, accel_q = profile.evaluate(t)
    y = inverse_many(rig, pose)
    J = jacobian_many(rig, pose)
    yd = np.einsum("nij,nj->ni", J, rate_q)
    ydd = np.einsum("nij,nj->ni", J, accel_q) + jdot_qdot_many(rig, pose, rate_q)
    return LegTrajectory(*(_frozen(x) for x in (t, pose, rate_q, accel_q, y, yd, ydd)))


# ---------------------------------------------------------------------------------------------
# Checks


def _distinct(value: float, limit: float, digits: int) -> tuple[str, str]:
    """``value`` and ``limit`` printed with ``digits`` decimals, or more (up to 6) when that
    would print them alike (a leg speed just over its limit)."""
    while digits < 6 and f"{value:.{digits}f}" == f"{limit:.{digits}f}":
        digits += 1
    return f"{value:.{digits}f}", f"{limit:.{digits}f}"


def _first_index(bad: np.ndarray) -> int | None:
    """First row of (N, 6) ``bad`` with any True, or None."""
    rows = np.flatnonzero(bad.any(axis=1))
    return int(rows[0]) if len(rows) else None


def check_trajectory(rig: "RigConfig", traj: LegTrajectory, margin_m: float | None = None) -> None:
    """Refuse ``traj`` at its first sample that leaves the workspace or asks too much of a leg.

    Every sample must pass :func:`~stewartd.workspace.check_poses` (legs inside the stroke less
    ``margin_m``, default ``workspace.leg_margin_m``; axis limits; conditioning), and every leg
    must keep ``|yd_d| <= workspace.max_leg_speed_m_s`` and ``|ydd_d| <= max_leg_accel_m_s2``
    (NaN breaks every limit). Raises :class:`TrajectoryRefused` for the earliest offending
    sample; at that sample a workspace violation is reported before speed, speed before
    acceleration, and the lowest-numbered leg first (``details`` lists them all). Returns None
    when the whole trajectory is fine.
    """
    ws = rig.workspace
    report = check_poses(rig, traj.pose, margin_m)
    k_pose = report.first_failure()
    too_fast = ~(np.abs(traj.yd_d) <= ws.max_leg_speed_m_s)
    too_hard = ~(np.abs(traj.ydd_d) <= ws.max_leg_accel_m_s2)
    k_speed = _first_index(too_fast)
    k_accel = _first_index(too_hard)
    found = [k for k in (k_pose, k_speed, k_accel) if k is not None]
    if not found:
        return None
    k = min(found)
    t = float(traj.t_s[k])
    refusals = []  # (kind, what, limit, value, reason)
    if k == k_pose:
        for v in report.violations(k):
            if v.kind in ("leg_min", "leg_max"):
                refusals.append(("workspace", f"leg {v.index}", f"{v.limit:.4f} m", v.value,
                                 v.describe()))
            elif v.kind == "axis":
                limit = (f"+/-{math.degrees(v.limit):.2f} deg" if _ANGULAR[v.index]
                         else f"+/-{v.limit * 1e3:.1f} mm")
                refusals.append(("workspace", AXES[v.index], limit, v.value, v.describe()))
            else:
                refusals.append(("workspace", "condition number of J", f"{v.limit:g}", v.value,
                                 v.describe()))
        if not refusals:  # a non-finite pose: check_poses refuses it without a named limit
            refusals.append(("workspace", "pose", "finite", math.nan,
                             f"the pose {traj.pose[k].tolist()} is not finite"))
    for i in np.flatnonzero(too_fast[k]):
        value = abs(float(traj.yd_d[k, i]))
        shown, limit = _distinct(value, ws.max_leg_speed_m_s, 3)
        refusals.append(("speed", f"leg {i + 1}", f"{ws.max_leg_speed_m_s:.3f} m/s", value,
                         f"leg {i + 1} speed {shown} m/s is above the limit {limit} m/s"))
    for i in np.flatnonzero(too_hard[k]):
        value = abs(float(traj.ydd_d[k, i]))
        shown, limit = _distinct(value, ws.max_leg_accel_m_s2, 2)
        refusals.append(("acceleration", f"leg {i + 1}", f"{ws.max_leg_accel_m_s2:.2f} m/s^2",
                         value, f"leg {i + 1} acceleration {shown} m/s^2 is above the limit "
                                f"{limit} m/s^2"))
    kind, what, limit, value, reason = refusals[0]
    raise TrajectoryRefused(t, k, kind, what, limit, value, reason,
                            tuple(r[4] for r in refusals))


class SumProfile(Profile):
    """The sum of several profiles (e.g. sines on some axes, a step on another), over the
    longest of their durations."""

    def __init__(self, profiles):
        self.profiles = tuple(profiles)
        if not self.profiles:
            raise TrajectoryError("a SumProfile needs at least one profile")
        self._duration_s = max(p.duration_s for p in self.profiles)

    def _evaluate(self, t):
        q, qd, qdd = (np.zeros((len(t), 6)) for _ in range(3))
        for p in self.profiles:
            a, b, c = p.evaluate(t)
            q += a
            qd += b
            qdd += c
        return q, qd, qdd
