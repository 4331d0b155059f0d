"""Motion profiles and the leg-space trajectories the controllers follow.

A :class:`Profile` is a pose ``q(t) = [u, v, w, alpha, beta, gamma]`` relative to neutral (m, rad)
on ``0 <= t <= duration_s``, with analytic rates and accelerations. :func:`sample` turns one into
a :class:`LegTrajectory` at the loop rate, through inverse kinematics and the Jacobian
(docs/paper-notes.md sections 1 and 2):

.. math::

    y_d = y(q), \\qquad \\dot y_d = J(q)\\, \\dot q, \\qquad
    \\ddot y_d = J(q)\\, \\ddot q + \\dot J(q, \\dot q)\\, \\dot q

and :func:`check_trajectory` refuses it, naming the first time and the limit broken, unless
every sample is inside the workspace (legs with margin, axis limits, conditioning) and every leg
speed and acceleration is inside ``workspace.max_leg_speed_m_s`` and ``max_leg_accel_m_s2``:
both the profile's analytic rates at the samples and what the loop actually commands, the leg
lengths ``y_d`` from one period to the next (first and second divided differences, with the
loop's hold before and after the segment), so that a motion over a few periods cannot hide its
speed between the samples.

:func:`quintic_min_duration_s` is the shortest duration of a quintic move (the loop's
``MoveProfile``) between two poses that keeps every leg within those limits
(:func:`quintic_move_limits` says which leg and which limit set it).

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
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.interpolate import CubicSpline

from stewartd.errors import StewartdError
from stewartd.files import open_regular
from stewartd.rig.geometry import (
    rotation_derivative_entries,
    rotation_entries,
    rotation_hessian_entries,
)
from stewartd.rig.kinematics import inverse_many, jacobian_many, solver_of
from stewartd.rig.workspace import _ANGULAR, AXES, check_poses

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig

__all__ = [
    "AXES", "CsvProfile", "LegTrajectory", "MIN_MOVE_PERIODS", "Profile", "QUINTIC_PEAK_ACCEL",
    "QUINTIC_PEAK_RATE", "QUINTIC_SAFETY", "QuinticLimits", "Ramped", "SineProfile",
    "StepProfile", "TrajectoryError", "TrajectoryFileError", "TrajectoryRefused",
    "check_trajectory", "quintic_min_duration_s", "quintic_move_limits", "sample", "smoothstep",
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
    magnitude of the leg speed in m/s or acceleration in m/s^2: the profile's at the sample, or
    the commanded lengths' mean speed over a period or second difference when those break the
    limit, see :func:`check_trajectory`), and ``details`` (every limit the sample breaks, one
    sentence each; the message names the first).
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


def cruise_step(t, duration_s: float, ramp_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A move's time scaling at a constant cruising speed: ``S(t)`` from 0 to 1 over
    ``duration_s``, its rate rising from rest along a raised cosine over ``ramp_s``, constant,
    then falling back to rest over the last ``ramp_s``; with ``dS/dt`` and ``d2S/dt2`` (per
    second, not per unit of normalised time). The cruising rate is ``1 / (duration_s -
    ramp_s)``: a move timed to a flow (the pump's) draws that flow for most of the move,
    where a quintic would draw 1.875 times its mean flow at its peak. The acceleration is
    continuous (it starts and ends at zero); ``2 ramp_s <= duration_s``."""
    T, r = float(duration_s), float(ramp_s)
    t = np.clip(np.asarray(t, dtype=float), 0.0, T)
    vc = 1.0 / (T - r)
    w = math.pi / r
    up = t < r
    down = t > T - r
    tu = np.where(down, T - t, t)  # the ramp down mirrors the ramp up
    ramp_s_ = vc * (0.5 * tu - np.sin(w * tu) / (2.0 * w))
    ramp_v = vc * 0.5 * (1.0 - np.cos(w * tu))
    ramp_a = vc * 0.5 * w * np.sin(w * tu)
    value = np.where(up, ramp_s_, np.where(down, 1.0 - ramp_s_, vc * (t - 0.5 * r)))
    rate = np.where(up | down, ramp_v, vc)
    accel = np.where(up, ramp_a, np.where(down, -ramp_a, 0.0))
    return np.minimum(value, 1.0), rate, accel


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

    ``axes`` maps an axis name (:data:`~stewartd.rig.workspace.AXES`) to ``(amplitudes,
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
            self._terms[a] = (_frozen(arrays[0]), _frozen(arrays[1]), _frozen(arrays[2]))

    @classmethod
    def paper_angular(cls, duration_s: float = 30.0) -> SineProfile:
        """docs/acceptance.md ``paper-angular``: roll, pitch and yaw each
        ``sin(0.2 * 2 pi t) + 0.5 sin(0.6 * 2 pi t)`` deg, together."""
        amps = (math.radians(1.0), math.radians(0.5))
        spec = (amps, (0.2, 0.6), (0.0, 0.0))
        return cls({"roll": spec, "pitch": spec, "yaw": spec}, duration_s)

    @classmethod
    def paper_translational(cls, duration_s: float = 30.0) -> SineProfile:
        """docs/acceptance.md ``paper-translational``: surge, sway and heave each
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
    def from_file(cls, path: str | Path) -> CsvProfile:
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
            with open_regular(path, "r", encoding="utf-8-sig") as fh:  # a FIFO would block
                text = fh.read()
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
    def for_rig(cls, rig: RigConfig, profile: Profile) -> Ramped:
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


def jdot_qdot_many(rig: RigConfig, poses: np.ndarray, pose_rates: np.ndarray,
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
    solver = solver_of(rig)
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


def sample(rig: RigConfig, profile: Profile, rate_hz: float | None = None) -> LegTrajectory:
    """Sample ``profile`` at ``rate_hz`` (default ``rig.loop.rate_hz``) from 0 to
    ``duration_s`` inclusive (:func:`sample_times`), with leg lengths from
    :func:`~stewartd.rig.kinematics.inverse_many`, leg velocities ``J q_dot`` and accelerations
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


#: Bound on the rounding of a leg length computed from a pose, in units of
#: ``eps * max |y_d|``: measured 1.2 on both reference rigs (20 000 reachable poses, float64
#: against an 80-bit long double evaluation of the same formula); 16 leaves a margin of 13.
LEG_ROUNDING_ULPS = 16.0


def _time_digits(h: float) -> int:
    """Decimals that tell apart times ``h`` apart (3 at 1 kHz, more at faster rates)."""
    return max(3, min(6, math.ceil(-math.log10(h) - 1e-9))) if h > 0 else 6


def _command_differences(traj: LegTrajectory, speed_limit: float, accel_limit: float,
                         held_y: np.ndarray | None, period_s: float):
    """What the loop commands between samples: mean leg speeds over each period and second
    divided differences of ``y_d`` held at ``held_y`` (default ``y_d[0]``) for a period before
    the first sample and at ``y_d[-1]`` for a period after the last (the loop holds there).

    Returns ``(v, too_fast, acc, too_hard, h)``: ``v`` (N + 1, 6), where row j is the mean speed
    over the period ending at sample j (row 0: from the hold to ``y_d[0]``; row N: the hold
    after, always 0); ``acc`` (N, 6), the second divided difference centred on sample k (over
    rows k and k + 1 of ``v``); ``too_fast`` and ``too_hard`` whether they break the limits
    beyond rounding; ``h`` (N + 1,) the periods (the first and last repeat their neighbours;
    ``period_s`` when there is a single sample).
    """
    y = np.asarray(traj.y_d, dtype=float)
    t = np.asarray(traj.t_s, dtype=float)
    n = len(t)
    h_in = np.diff(t)
    if n >= 2 and not np.all(h_in > 0):
        raise TrajectoryError("the sample times of a trajectory must increase strictly")
    first, last = (float(h_in[0]), float(h_in[-1])) if n >= 2 else (period_s, period_s)
    h = np.concatenate([[first], h_in, [last]])
    start = y[0] if held_y is None else np.asarray(held_y, dtype=float).reshape(6)
    dy = np.empty((n + 1, 6))
    dy[0] = y[0] - start
    dy[1:n] = np.diff(y, axis=0)
    dy[n] = 0.0  # held at y_d[-1] after the segment
    with np.errstate(invalid="ignore", over="ignore"):
        finite = np.abs(y[np.isfinite(y)])
        scale = max(1.0, float(finite.max())) if finite.size else 1.0  # m
        delta = LEG_ROUNDING_ULPS * np.finfo(float).eps * scale
        v = dy / h[:, None]
        # a difference of two lengths each within delta of the exact one: 2 delta / h
        too_fast = ~(np.abs(v) <= speed_limit + 2.0 * delta / h[:, None])
        acc = 2.0 * (v[1:] - v[:-1]) / (h[1:] + h[:-1])[:, None]
        # (2 delta / h_a + 2 delta / h_b) * 2 / (h_a + h_b) = 4 delta / (h_a h_b)
        too_hard = ~(np.abs(acc) <= accel_limit + (4.0 * delta / (h[1:] * h[:-1]))[:, None])
    return v, too_fast, acc, too_hard, h


def check_trajectory(rig: RigConfig, traj: LegTrajectory, margin_m: float | None = None,
                     held_y=None) -> None:
    """Refuse ``traj`` at its first sample that leaves the workspace or asks too much of a leg.

    Every sample must pass :func:`~stewartd.rig.workspace.check_poses` (legs inside the stroke less
    ``margin_m``, default ``workspace.leg_margin_m``; axis limits; conditioning), and every leg
    must keep ``|yd_d| <= workspace.max_leg_speed_m_s`` and ``|ydd_d| <= max_leg_accel_m_s2``
    (NaN breaks every limit).

    The loop does not follow the analytic rates between samples: it commands ``y_d[k]`` in
    cycle k and holds ``held_y`` (default ``y_d[0]``: a segment starts where the loop holds,
    which :class:`MoveProfile` and ``ControlLoop.run`` ensure) before the
    segment and ``y_d[-1]`` after it. So the commanded lengths are checked too, with the
    periods ``h`` from ``traj.t_s``:

    - the mean speed over each period, ``|y_d[k+1] - y_d[k]| / h_k`` (and from ``held_y`` to
      ``y_d[0]``), against the speed limit. For any profile it is the mean of the leg's speed
      over the period (the fundamental theorem of calculus), so a profile whose continuous leg
      speed is within the limit passes it.
    - the second divided difference ``2 (v_k - v_{k-1}) / (h_{k-1} + h_k)`` of the held
      sequence against the acceleration limit. For a leg length that is C1 with a piecewise
      continuous second derivative (every profile here, the clamped spline's ends and the
      holds included) it is a weighted mean of the leg acceleration over the two periods (the
      weight is the hat function, positive, of unit mass), so a profile whose continuous leg
      acceleration is within the limit passes it too; a profile that does not start at rest
      (a velocity step from the hold) does not.

    The only allowance is for rounding: each leg length is within ``delta = 16 eps max(1 m,
    max|y_d|)`` of its exact value (:data:`LEG_ROUNDING_ULPS`), so a mean speed may be off by
    ``2 delta / h`` (1.4e-11 m/s at 1 kHz on a 1.9 m leg) and a second difference by
    ``4 delta / (h_a h_b)`` (2.7e-8 m/s^2). These refusals catch what the analytic samples
    miss: a 25 mm quintic move over one period has zero rate and acceleration at both of its
    samples, and its legs move at 20 m/s between them.

    Raises :class:`TrajectoryRefused` for the earliest offending sample. A mean speed over the
    period ending at sample k and a second difference over the periods either side of sample
    k - 1 are reported at sample k (the last sample for the hold after): the leg has broken
    the limit by then, and a limit crossed while rising is reported at the sample where the
    analytic value crosses it. At that sample a workspace violation is reported before speed,
    speed before acceleration, the analytic value before the commanded difference, and the
    lowest-numbered leg first (``details`` lists them all). Returns None when the whole
    trajectory is fine.
    """
    ws = rig.workspace
    n = len(traj.t_s)
    if n == 0:
        return None
    report = check_poses(rig, traj.pose, margin_m)
    k_pose = report.first_failure()
    too_fast = ~(np.abs(traj.yd_d) <= ws.max_leg_speed_m_s)
    too_hard = ~(np.abs(traj.ydd_d) <= ws.max_leg_accel_m_s2)
    v, fast_cmd, acc, hard_cmd, h = _command_differences(
        traj, ws.max_leg_speed_m_s, ws.max_leg_accel_m_s2, held_y, 1.0 / rig.loop.rate_hz)
    # reported at sample j: the mean speed of row j of v (rows 0..N-1; row N, the hold after,
    # is 0) and the second difference centred on sample j - 1; the one centred on the last
    # sample is reported there too
    fast_at = fast_cmd[:n]
    hard_at = np.zeros((n, 6), dtype=bool)
    hard_at[1:] = hard_cmd[:n - 1]
    hard_at[n - 1] |= hard_cmd[n - 1]
    k_speed = _first_index(too_fast)
    k_accel = _first_index(too_hard)
    k_speed_cmd = _first_index(fast_at)
    k_accel_cmd = _first_index(hard_at)
    found = [k for k in (k_pose, k_speed, k_accel, k_speed_cmd, k_accel_cmd) if k is not None]
    if not found:
        return None
    k = min(found)
    t = float(traj.t_s[k])
    refusals = []  # (kind, what, limit, value, reason)
    if k == k_pose:
        for viol in report.violations(k):
            if viol.kind in ("leg_min", "leg_max"):
                refusals.append(("workspace", f"leg {viol.index}", f"{viol.limit:.4f} m",
                                 viol.value, viol.describe()))
            elif viol.kind == "axis":
                limit = (f"+/-{math.degrees(viol.limit):.2f} deg" if _ANGULAR[viol.index]
                         else f"+/-{viol.limit * 1e3:.1f} mm")
                refusals.append(("workspace", AXES[viol.index], limit, viol.value,
                                 viol.describe()))
            else:
                refusals.append(("workspace", "condition number of J", f"{viol.limit:g}",
                                 viol.value, viol.describe()))
        if not refusals:  # a non-finite pose: check_poses refuses it without a named limit
            refusals.append(("workspace", "pose", "finite", math.nan,
                             f"the pose {traj.pose[k].tolist()} is not finite"))
    speed_limit = f"{ws.max_leg_speed_m_s:.3f} m/s"
    accel_limit = f"{ws.max_leg_accel_m_s2:.2f} m/s^2"
    for i in np.flatnonzero(too_fast[k]):
        value = abs(float(traj.yd_d[k, i]))
        shown, limit = _distinct(value, ws.max_leg_speed_m_s, 3)
        refusals.append(("speed", f"leg {i + 1}", speed_limit, value,
                         f"leg {i + 1} speed {shown} m/s is above the limit {limit} m/s"))
    t_s = np.asarray(traj.t_s, dtype=float)
    digits = _time_digits(float(h[k]))

    def period(j: int) -> str:  # row j of v: the period ending at sample j
        if j == 0:
            if held_y is None:
                return "held before the profile"
            return f"from where the loop holds to t = {t_s[0]:.{digits}f} s"
        if j >= n:
            return "held after the profile"
        return f"t = {t_s[j - 1]:.{digits}f} s to {t_s[j]:.{digits}f} s"

    for i in np.flatnonzero(fast_at[k]):
        value = abs(float(v[k, i]))
        shown, limit = _distinct(value, ws.max_leg_speed_m_s, 3)
        travel = abs(float(v[k, i] * h[k]))
        refusals.append((
            "speed", f"leg {i + 1}", speed_limit, value,
            f"the command moves leg {i + 1} {travel * 1e3:.1f} mm in one period ({period(k)}): "
            f"a mean speed of {shown} m/s, above the limit {limit} m/s"))
    for i in np.flatnonzero(too_hard[k]):
        value = abs(float(traj.ydd_d[k, i]))
        shown, limit = _distinct(value, ws.max_leg_accel_m_s2, 2)
        refusals.append(("acceleration", f"leg {i + 1}", accel_limit, value,
                         f"leg {i + 1} acceleration {shown} m/s^2 is above the limit "
                         f"{limit} m/s^2"))
    centres = ([k - 1] if k >= 1 else []) + ([k] if k == n - 1 else [])
    for i in np.flatnonzero(hard_at[k]):
        c = next(c for c in centres if hard_cmd[c, i])
        value = abs(float(acc[c, i]))
        shown, limit = _distinct(value, ws.max_leg_accel_m_s2, 2)
        refusals.append((
            "acceleration", f"leg {i + 1}", accel_limit, value,
            f"the command changes the mean speed of leg {i + 1} from {float(v[c, i]):.3f} m/s "
            f"({period(c)}) to {float(v[c + 1, i]):.3f} m/s ({period(c + 1)}): {shown} m/s^2, "
            f"above the limit {limit} m/s^2"))
    kind, what, limit, value, reason = refusals[0]
    raise TrajectoryRefused(t, k, kind, what, limit, value, reason,
                            tuple(r[4] for r in refusals))


# ---------------------------------------------------------------------------------------------
# Quintic moves


#: The quintic smoothstep's peak rate: ``max S'(s) = S'(1/2) = 30 (1/4)^2 = 15/8``.
QUINTIC_PEAK_RATE = 15.0 / 8.0
#: Its peak acceleration: ``S''(s) = 60 s (1 - s) (1 - 2 s)`` peaks where ``S''' = 60 (1 - 6 s
#: + 6 s^2) = 0``, at ``s = 1/2 -+ sqrt(3)/6``, where ``s (1 - s) = 1/6`` and ``|1 - 2 s| =
#: 1/sqrt(3)``: ``|S''| = 10 / sqrt(3)``.
QUINTIC_PEAK_ACCEL = 10.0 / math.sqrt(3.0)
#: The shortest move, in control periods: shorter than this the loop's rate limiter and the
#: valves (a 13 ms spool) cannot follow the profile's shape anyway.
MIN_MOVE_PERIODS = 10
#: Applied to the duration at which the sampled peaks meet a limit exactly: covers the grid's
#: underestimate of the peaks (below 5e-5 of a peak with 401 points, see
#: :func:`quintic_move_limits`) two hundred times over; at the minimum the leg that sets it
#: peaks 1 % (speed) or 2 % (acceleration) below its limit.
QUINTIC_SAFETY = 1.01
_QUINTIC_POINTS = 401


@dataclass(frozen=True)
class QuinticLimits:
    """What limits a quintic move from pose ``a`` to pose ``b`` (see :func:`quintic_move_limits`).

    ``peak_rate_m`` (6,): per leg ``max |dy/dtau|`` (m) over the normalised time ``tau = t / T``,
    so the leg's peak speed over a duration ``T`` is ``peak_rate_m / T``; ``peak_accel_m`` (6,):
    ``max |d2y/dtau2|`` (m), the peak acceleration being ``peak_accel_m / T^2``; ``travel_m``
    (6,): the length of each leg's path (its net change when it moves one way, as it does on a
    short move); ``exact_s`` (6,): per leg the duration at which its sampled peak speed or
    acceleration meets its limit exactly; ``duration_s``: the minimum,
    ``max(QUINTIC_SAFETY * max(exact_s), MIN_MOVE_PERIODS / rate_hz)``; ``leg`` (1-based) the
    leg that sets it and ``limited_by`` which limit (``"speed"``, ``"acceleration"`` or
    ``"periods"``, the shortest move the loop makes).
    """

    duration_s: float
    leg: int
    limited_by: str
    exact_s: np.ndarray
    travel_m: np.ndarray
    peak_rate_m: np.ndarray
    peak_accel_m: np.ndarray


def _pose6(name: str, pose) -> np.ndarray:
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (6,) or not np.all(np.isfinite(pose)):
        raise TrajectoryError(f"{name}: a pose is six finite numbers (m and rad), got "
                              f"{pose.tolist()}")
    return pose


def quintic_move_limits(rig: RigConfig, a, b, points: int = _QUINTIC_POINTS) -> QuinticLimits:
    """The leg speeds and accelerations of a quintic move ``q(t) = a + S(t / T) (b - a)`` (the
    loop's ``MoveProfile``; ``S`` the :func:`smoothstep`) and the shortest ``T`` that keeps them
    within ``workspace.max_leg_speed_m_s`` and ``max_leg_accel_m_s2``.

    The leg lengths are not linear in the pose, so the leg path is sampled densely: at
    ``points`` (made odd, so that tau = 1/2 is one) normalised times ``tau`` in [0, 1] plus the
    straight line's acceleration peaks ``1/2 -+ sqrt(3)/6``, with ``s = S(tau)`` and, along the
    pose line ``q(s) = a + s d`` (``d = b - a``), ``dy/ds = J(q) d`` and ``d2y/ds2 = J_dot(q, d)
    d`` (batched: :func:`~stewartd.rig.kinematics.jacobian_many`, :func:`jdot_qdot_many`). By the
    chain rule

    .. math::

        \\frac{dy}{dt} = \\frac{y'(s) S'(\\tau)}{T}, \\qquad
        \\frac{d^2y}{dt^2} = \\frac{y''(s) S'(\\tau)^2 + y'(s) S''(\\tau)}{T^2}

    so a leg's peak speed is ``R / T`` and its peak acceleration ``A / T^2``, with ``R`` and
    ``A`` the sampled maxima over tau, and both limits hold from ``T = max(R / v_max,
    sqrt(A / a_max))`` on. For a straight line in leg space (``y'`` constant, no ``y''``) that
    is the closed form ``R = 15/8 dy`` (:data:`QUINTIC_PEAK_RATE`) and ``A = 10/sqrt(3) dy``
    (:data:`QUINTIC_PEAK_ACCEL`). The grid's maximum of a peak ``f`` is at most
    ``max|f''| h^2 / 8`` below the true one (the peak lies within ``h / 2`` of a point): for
    the straight line ``2 h^2`` of the speed and ``8 h^2`` of the acceleration, below 5e-5 with
    401 points (``h = 1/400``; 1001 points change the minimum by less than 1e-5 of it);
    :data:`QUINTIC_SAFETY` covers it. The minimum is at least
    :data:`MIN_MOVE_PERIODS` (10) periods of ``rig.loop.rate_hz``: a shorter move is shorter
    than the rate limiter and the valves' 13 ms spool can follow. The path's workspace is not
    checked here (:func:`check_trajectory` does that). Takes about 3 ms: plan it, do not run it
    in a control cycle.
    """
    a = _pose6("a", a)
    b = _pose6("b", b)
    points = int(points)
    if points < 3:
        raise TrajectoryError(f"points must be at least 3, got {points}")
    points += 1 - points % 2
    r3 = math.sqrt(3.0) / 6.0
    tau = np.union1d(np.linspace(0.0, 1.0, points), [0.5 - r3, 0.5 + r3])
    s, sd, sdd = smoothstep(tau)
    d = b - a
    q = a + np.outer(s, d)
    y = inverse_many(rig, q)
    y1 = np.einsum("nij,j->ni", jacobian_many(rig, q), d)  # dy/ds
    y2 = jdot_qdot_many(rig, q, np.broadcast_to(d, q.shape))  # d2y/ds2 (no q'' on a line)
    rate = np.abs(y1 * sd[:, None]).max(axis=0)
    accel = np.abs(y2 * (sd * sd)[:, None] + y1 * sdd[:, None]).max(axis=0)
    travel = np.abs(np.diff(y, axis=0)).sum(axis=0)
    ws = rig.workspace
    t_speed = rate / ws.max_leg_speed_m_s
    t_accel = np.sqrt(accel / ws.max_leg_accel_m_s2)
    exact = np.maximum(t_speed, t_accel)
    # the lowest-numbered leg among those that set it (the legs of a pure heave tie, to rounding)
    leg = int(np.flatnonzero(exact >= exact.max() * (1.0 - 1e-9))[0])
    floor = MIN_MOVE_PERIODS / rig.loop.rate_hz
    duration = QUINTIC_SAFETY * float(exact[leg])
    if duration < floor:
        duration, limited_by = floor, "periods"
    else:
        limited_by = "speed" if t_speed[leg] >= t_accel[leg] else "acceleration"
    return QuinticLimits(duration, leg + 1, limited_by,
                         *(_frozen(x) for x in (exact, travel, rate, accel)))


def quintic_min_duration_s(rig: RigConfig, a, b) -> float:
    """The shortest duration (s) of a quintic smoothstep move from pose ``a`` to pose ``b`` (m
    and rad; the loop's ``MoveProfile``) that keeps every leg within
    ``workspace.max_leg_speed_m_s`` and ``max_leg_accel_m_s2``: the duration at which the
    sampled peaks meet the limits exactly, times :data:`QUINTIC_SAFETY` (1.01), and never less
    than :data:`MIN_MOVE_PERIODS` (10) periods of ``rig.loop.rate_hz`` (10 ms at 1 kHz: a
    shorter motion is shorter than the rate limiter and the valves' 13 ms spool can follow).
    See :func:`quintic_move_limits` for the method and for which leg and limit set it."""
    return quintic_move_limits(rig, a, b).duration_s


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


class MoveProfile(Profile):
    """From pose a to pose b with a quintic smoothstep over ``duration_s`` (C2: starts and
    ends at rest), or, given ``ramp_s``, at a cruising speed between two raised-cosine ramps
    (:func:`cruise_step`: the loop's engage and park, timed to the pump's flow)."""

    def __init__(self, a, b, duration_s: float, ramp_s: float | None = None):
        self.a = np.asarray(a, dtype=float)
        self.b = np.asarray(b, dtype=float)
        self._duration_s = float(duration_s)
        self.ramp_s = None if ramp_s is None else float(ramp_s)

    def _evaluate(self, t):
        d = self.b - self.a
        T = self._duration_s
        if self.ramp_s is not None:
            s, ds, dds = cruise_step(t, T, self.ramp_s)
            return self.a + np.outer(s, d), np.outer(ds, d), np.outer(dds, d)
        s, ds, dds = smoothstep(t / T)
        return (self.a + np.outer(s, d), np.outer(ds / T, d), np.outer(dds / T**2, d))


class JumpProfile:
    """The speed profile of a straight move of ``distance_m`` (the longest leg's) that starts at
    ``v0_m_s`` along it: up to ``v_max`` at ``a_max``, cruise, down to rest at ``a_max``; a
    triangle where the distance is too short to reach ``v_max``. A start too fast to stop in
    the distance at ``a_max`` slows down at the deceleration that stops it there (above
    ``a_max``: the only way to stay on the line). A host's jump, followed by the loop between
    its samples (``ControlLoop.setpoint``).

    ``at(t)`` gives ``(fraction, fraction per s, fraction per s^2)`` of the line at ``t`` s from
    its start: the leg commands are ``y_from + fraction * dy`` and their derivatives ``dy``
    times the others."""

    __slots__ = ("distance_m", "v0", "vp", "a1", "a3", "t1", "t2", "duration_s", "_d1", "_d2")

    def __init__(self, distance_m: float, v0_m_s: float, v_max: float, a_max: float):
        u = float(distance_m)
        if not u > 0.0:
            raise ValueError(f"a jump needs a positive distance, got {distance_m!r}")
        v0 = min(max(float(v0_m_s), 0.0), v_max)
        if u >= (v_max**2 - v0**2) / (2 * a_max) + v_max**2 / (2 * a_max):
            vp, a1, a3 = v_max, a_max, a_max
            t1 = (vp - v0) / a1
            d1 = (vp**2 - v0**2) / (2 * a1)
            t2 = (u - d1 - vp**2 / (2 * a3)) / vp
        elif u >= v0**2 / (2 * a_max):
            vp = math.sqrt((2 * a_max * u + v0**2) / 2)
            a1 = a3 = a_max
            t1, t2 = (vp - v0) / a1, 0.0
            d1 = (vp**2 - v0**2) / (2 * a1)
        else:  # too fast to stop at a_max: stop at the deceleration the distance needs
            vp, a1, t1, t2, d1 = v0, a_max, 0.0, 0.0, 0.0
            a3 = v0**2 / (2 * u)
        self.distance_m, self.v0, self.vp, self.a1, self.a3 = u, v0, vp, a1, a3
        self.t1, self.t2 = t1, t2
        self._d1, self._d2 = d1, d1 + vp * t2
        self.duration_s = t1 + t2 + vp / a3

    def at(self, t_s: float) -> tuple[float, float, float]:
        u = self.distance_m
        if t_s <= 0.0:
            return 0.0, self.v0 / u, (self.a1 if self.t1 > 0.0 else 0.0) / u
        if t_s < self.t1:
            v = self.v0 + self.a1 * t_s
            return (self.v0 * t_s + 0.5 * self.a1 * t_s * t_s) / u, v / u, self.a1 / u
        t = t_s - self.t1
        if t < self.t2:
            return (self._d1 + self.vp * t) / u, self.vp / u, 0.0
        t -= self.t2
        if t_s >= self.duration_s:
            return 1.0, 0.0, 0.0
        v = self.vp - self.a3 * t
        return (self._d2 + self.vp * t - 0.5 * self.a3 * t * t) / u, v / u, -self.a3 / u
