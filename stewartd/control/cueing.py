"""Classical washout motion cueing (Reid and Nahon, UTIAS reports 296, 307 and 319).

A host sends, each sample, the specific force ``f`` (m/s^2) and the angular rates ``omega``
(rad/s) at the pilot's station in vehicle body axes; :class:`ClassicalWashout` turns them into a
platform pose ``[surge_m, sway_m, heave_m, roll_rad, pitch_rad, yaw_rad]`` that stays near
neutral: the onset of a cue is rendered, its sustained part washed out.

Conventions
-----------
*Input axes* (``CueingConfig.input_axes``): ``"frd"`` (the default, as aviation hosts send):
x forward, y right, z down; at rest ``f = (0, 0, -g)``; ``p, q, r`` positive right wing down,
nose up, nose right. ``"flu"``: x forward, y left, z up (stewartd's own axes); at rest
``f = (0, 0, +g)``. An FRD vector becomes FLU by ``(x, -y, -z)``, rates by ``(p, -q, -r)``.

*Output* (stewartd's pose, :mod:`stewartd.rig.kinematics`): the platform frame relative to
neutral in the base frame, x surge (forward), y sway (left: z is up and the frame is
right-handed), z heave (up); ``R = Rx(roll) Ry(pitch) Rz(yaw)`` (:mod:`stewartd.rig.geometry`).
With z up, positive pitch lowers the nose and positive yaw turns the nose left: an FRD host's
nose-up cue is a *negative* pitch here, its roll keeps its sign.

*Gravity*: the heave channel takes ``f_z - g`` (FLU), so the host's ``-g`` at rest cancels
exactly when ``gravity_m_s2`` is the value the host uses: at rest the output is exactly
neutral.

The channels (each input scaled by its ``gain``, then soft-limited to its ``input_limit``,
:func:`soft_limit`)
--------------------------------------------------------------------------------------------
*Translational*, per axis: high-pass on the specific force (gravity removed) followed by the
double integration, realised as one stable filter from acceleration to position,

.. math::

    \\frac{x(s)}{a(s)} = \\frac{1}{s^2}\\,\\frac{s^2}{s^2 + 2\\zeta\\omega_n s + \\omega_n^2}
    \\left(\\frac{s}{s + \\omega_b}\\right)^{[\\mathrm{order}=3]}

Third order (the default) returns the platform to neutral after a sustained cue (final value
theorem: ``x(inf) = lim s X(s) = 0`` for a step); second order leaves ``a / omega_n^2``.

*Tilt coordination* (x and y): the specific force low-passed,
``f_lp = omega_n^2 / (s^2 + 2 zeta omega_n s + omega_n^2) f``, becomes the tilt whose gravity
vector in the platform frame, ``R^T (0, 0, g)``, has those x and y components. With
stewartd's ``R = Rx Ry``, ``R^T (0, 0, g) = g (-sin(pitch) cos(roll), sin(roll), ...)``, hence

.. math::

    \\phi = \\arcsin(f_{y,lp} / g), \\qquad \\theta = -\\arcsin(f_{x,lp} / (g \\cos\\phi))

(FLU components), each clipped to ``max_tilt_deg`` and rate limited to ``rate_limit_deg_s``
(below the semicircular canals' threshold, about 3 deg/s) so that the tilt is not perceived as
a rotation. The translational channels are not fed the tilt's gravity component (the
classical algorithm's two paths, the high- and the low-pass, take the same scaled force).

*Rotational*, per axis: the body rates (scaled, limited) turned into Euler-angle rates for
stewartd's ``Rx Ry Rz`` at the current output attitude (``attitude_rates = "euler"``:
``roll' = (cos(yaw) w_x - sin(yaw) w_y) / cos(pitch)``, ``pitch' = sin(yaw) w_x + cos(yaw) w_y``,
``yaw' = w_z - sin(pitch) roll'``) or taken as they are (``"small-angle"``), then

.. math::

    \\frac{\\alpha(s)}{\\dot\\alpha(s)} = \\frac{s}{s^2 + 2\\zeta\\omega_n s + \\omega_n^2}
    \\;(\\mathrm{order}\\ 2), \\qquad \\frac{1}{s + \\omega_n}\\;(\\mathrm{order}\\ 1)

(a high-pass of order 2 or 1 and an integration): order 2 washes a constant rate out to zero
attitude, order 1 leaves ``rate / omega_n``. Roll and pitch are the rotational angle plus the
tilt.

Discretisation
--------------
Every linear filter is discretised exactly for an input held over the sample (zero-order
hold: the matrix exponential of the state-space form, computed once); all of them are one
block-diagonal system stepped with two matrix products into preallocated buffers. ``step(u_k)``
returns the filters' outputs at ``t_(k+1)`` (the input held over ``[t_k, t_(k+1))``, as the
velocity estimator does): the continuous filters' step responses are met at the sample
instants to rounding. The scaling, the limiters, the tilt's arcsine and rate limit and the
Euler-rate transform are memoryless (or one-state) and evaluated on Python floats.

Pure: numpy and scipy, no I/O, clock or logging; ``dt_s`` is given.
"""

from __future__ import annotations

import math
from types import MappingProxyType

import numpy as np
from scipy.linalg import block_diag, expm
from scipy.signal import tf2ss

# the washout's config models are the rig file's ([host.cueing]); here for the module's users
from stewartd.rig.config import (  # noqa: F401
    STANDARD_GRAVITY_M_S2,
    CueingConfig,
    Flag,
    Knee,
    RotationalChannel,
    StrictModel,
    TiltChannel,
    TiltDeg,
    TranslationalChannel,
)
from stewartd.rig.geometry import rotation_entries

# ---------------------------------------------------------------------------------------------
# Limiters


def soft_limit(x: float, limit: float, knee: float) -> float:
    """``x`` unchanged for ``|x| <= knee limit``, then bent smoothly towards ``limit``:

    .. math::

        y = \\mathrm{sign}(x)\\,\\left(k + (L - k)\\tanh\\frac{|x| - k}{L - k}\\right),
        \\qquad k = \\mathrm{knee}\\, L

    Odd, monotone, continuous with its first derivative (slope 1 at the knee, falling to 0),
    never more than ``limit`` in magnitude, and 1-Lipschitz: ``|y(a) - y(b)| <= |a - b|``, so
    a limited signal never moves faster than the signal itself. ``knee = 1`` is a hard clip.
    """
    a = abs(x)
    k = knee * limit
    if a <= k:
        return x
    w = limit - k
    if w <= 0.0:
        return math.copysign(limit, x)
    # min: k + w tanh(.) can round one ulp past the limit when tanh rounds to 1
    return math.copysign(min(k + w * math.tanh((a - k) / w), limit), x)


def soft_limit_array(x, limits, knee: float, out: np.ndarray | None = None) -> np.ndarray:
    """:func:`soft_limit` elementwise, ``limits`` broadcast against ``x``."""
    x = np.asarray(x, dtype=float)
    return SoftLimiter(np.broadcast_to(np.asarray(limits, dtype=float), x.shape), knee)(x, out)


class SoftLimiter:
    """:func:`soft_limit` on arrays of one shape with fixed ``limits``: the knees precomputed,
    and nothing but three array operations while no element is past its knee."""

    def __init__(self, limits, knee: float):
        self.limits = np.array(limits, dtype=float)
        self._k = knee * self.limits
        self._w = self.limits - self._k
        self._hard = self._w <= 0
        self._w_safe = np.where(self._hard, 1.0, self._w)
        self._abs = np.zeros(self.limits.shape)
        self._over = np.zeros(self.limits.shape, dtype=bool)

    def __call__(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        if out is None:
            out = np.empty(self.limits.shape)
        a = np.abs(x, out=self._abs)
        over = np.greater(a, self._k, out=self._over)
        if out is not x:
            out[...] = x
        if over.any():
            k, w = self._k[over], self._w_safe[over]
            limits = self.limits[over]
            bent = np.where(self._hard[over], limits,
                            np.minimum(k + w * np.tanh((a[over] - k) / w), limits))
            out[over] = np.copysign(bent, x[over])
        return out


def limit_pose(pose, limits, knee: float = 0.8, out: np.ndarray | None = None) -> np.ndarray:
    """A pose (6,) or poses (N, 6) soft-limited per axis to ``limits`` (6,) in m and rad (for a
    rig, ``rig.pose_limits.as_array()``, or a margin inside it): the limiter of
    :func:`soft_limit`, so a continuous pose stream stays continuous and no faster than it was.
    The supervisor still checks every pose in leg space; this keeps cueing from asking for
    what it would refuse."""
    limits = np.asarray(limits, dtype=float)
    if limits.shape != (6,) or not np.all(limits > 0):
        raise ValueError(f"limits: six positive per-axis limits expected, got {limits!r}")
    return soft_limit_array(pose, limits, knee, out)


# ---------------------------------------------------------------------------------------------
# Configuration


def _preset(*, gain, trans_limit, wn_xy, wb_xy, wn_z, wb_z, tilt_gain, tilt_limit, max_tilt,
            tilt_rate, rot_limit, wn_rot, wn_yaw) -> CueingConfig:
    xy = dict(gain=gain, input_limit_m_s2=trans_limit, omega_n_rad_s=wn_xy, omega_b_rad_s=wb_xy)
    tilt = dict(gain=tilt_gain, input_limit_m_s2=tilt_limit, omega_n_rad_s=5.0,
                max_tilt_deg=max_tilt, rate_limit_deg_s=tilt_rate)
    rot = dict(gain=gain, input_limit_deg_s=rot_limit, omega_n_rad_s=wn_rot)
    return CueingConfig(
        surge=TranslationalChannel(**xy), sway=TranslationalChannel(**xy),
        heave=TranslationalChannel(gain=gain, input_limit_m_s2=trans_limit,
                                   omega_n_rad_s=wn_z, omega_b_rad_s=wb_z),
        pitch_tilt=TiltChannel(**tilt), roll_tilt=TiltChannel(**tilt),
        roll=RotationalChannel(**rot), pitch=RotationalChannel(**rot),
        yaw=RotationalChannel(**{**rot, "omega_n_rad_s": wn_yaw}),
    )


#: Starting points sized for the motion bed (``config/motion-bed.toml``: +/-0.32 m, +/-25 deg),
#: not published tunings. ``conservative``: no input whatever leaves the pose limits (each
#: channel's limit times its filter's impulse-response L1 norm, tilt included);
#: ``default``: a step at every input limit stays inside them; ``aggressive``: lower breaks,
#: higher gains and tilt rate, and relies on :func:`limit_pose` for the largest cues. The
#: tests hold each to its claim.
PRESETS: MappingProxyType[str, CueingConfig] = MappingProxyType({
    "conservative": _preset(gain=0.4, trans_limit=2.5, wn_xy=3.0, wb_xy=1.0, wn_z=4.0, wb_z=1.0,
                            tilt_gain=0.4, tilt_limit=2.0, max_tilt=10.0, tilt_rate=2.0,
                            rot_limit=18.0, wn_rot=1.5, wn_yaw=1.5),
    "default": _preset(gain=0.6, trans_limit=3.0, wn_xy=2.5, wb_xy=0.5, wn_z=4.0, wb_z=1.0,
                       tilt_gain=0.6, tilt_limit=3.0, max_tilt=15.0, tilt_rate=3.0,
                       rot_limit=25.0, wn_rot=1.0, wn_yaw=1.0),
    "aggressive": _preset(gain=0.8, trans_limit=4.0, wn_xy=2.0, wb_xy=0.3, wn_z=3.0, wb_z=0.5,
                          tilt_gain=0.8, tilt_limit=4.0, max_tilt=20.0, tilt_rate=3.5,
                          rot_limit=40.0, wn_rot=0.8, wn_yaw=0.8),
})


# ---------------------------------------------------------------------------------------------
# Filters


def translational_tf(ch: TranslationalChannel) -> tuple[list[float], list[float]]:
    """(num, den) of position over specific force for one translational channel."""
    wn, z = ch.omega_n_rad_s, ch.zeta
    den2 = [1.0, 2 * z * wn, wn * wn]
    if ch.order == 3:
        return [1.0, 0.0], list(np.polymul(den2, [1.0, ch.omega_b_rad_s]))
    return [1.0], den2


def tilt_tf(ch: TiltChannel) -> tuple[list[float], list[float]]:
    """(num, den) of the tilt channel's low-pass."""
    wn, z = ch.omega_n_rad_s, ch.zeta
    return [wn * wn], [1.0, 2 * z * wn, wn * wn]


def rotational_tf(ch: RotationalChannel) -> tuple[list[float], list[float]]:
    """(num, den) of attitude over Euler-angle rate for one rotational channel."""
    wn, z = ch.omega_n_rad_s, ch.zeta
    if ch.order == 2:
        return [1.0, 0.0], [1.0, 2 * z * wn, wn * wn]
    return [1.0], [1.0, wn]


def discretise_zoh(tfs, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The SISO filters ``tfs`` ((num, den) pairs, strictly proper) as one block-diagonal
    discrete system ``x' = Ad x + Bd u``, ``y = C x`` (input i drives output i), exact for an
    input held over each period: ``[[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] dt)``."""
    As, Bs, Cs = [], [], []
    for num, den in tfs:
        A, B, C, D = tf2ss(num, den)
        if np.any(D != 0):
            raise ValueError("discretise_zoh: strictly proper filters only")
        As.append(A)
        Bs.append(B)
        Cs.append(C)
    A, B, C = block_diag(*As), block_diag(*Bs), block_diag(*Cs)
    n, m = B.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = A * dt_s
    big[:n, n:] = B * dt_s
    E = expm(big)
    return E[:n, :n].copy(), E[:n, n:].copy(), np.ascontiguousarray(C)


# ---------------------------------------------------------------------------------------------
# The algorithm


class ClassicalWashout:
    """Classical washout at sample period ``dt_s``; ``step(f, omega)`` once per sample.

    ``pose_limits`` (6,) in m and rad, if given, soft-limits the output pose
    (:func:`limit_pose`, the config's ``soft_knee``). The returned pose is the object's own
    buffer, overwritten by the next step: copy it to keep it.
    """

    def __init__(self, config: CueingConfig, dt_s: float, pose_limits=None):
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s: a positive finite sample period expected, got {dt_s!r}")
        self.config = config
        self.dt_s = float(dt_s)
        c = config
        self._trans = (c.surge, c.sway, c.heave)
        self._tilts = (c.pitch_tilt, c.roll_tilt)
        self._rots = (c.roll, c.pitch, c.yaw)
        self._frd = c.input_axes == "frd"
        self._g = c.gravity_m_s2
        self._knee = c.soft_knee
        self._euler = c.attitude_rates == "euler"
        self._inertial = c.inertial_transform
        self._rot_limits = tuple(math.radians(ch.input_limit_deg_s) for ch in self._rots)
        self._sin_max_tilt = (math.sin(math.radians(c.pitch_tilt.max_tilt_deg)),
                              math.sin(math.radians(c.roll_tilt.max_tilt_deg)))
        self._tilt_step = (math.radians(c.pitch_tilt.rate_limit_deg_s) * self.dt_s,
                           math.radians(c.roll_tilt.rate_limit_deg_s) * self.dt_s)
        tfs = ([translational_tf(ch) for ch in self._trans] + [tilt_tf(ch) for ch in self._tilts]
               + [rotational_tf(ch) for ch in self._rots])
        self._Ad, self._Bd, self._C = discretise_zoh(tfs, self.dt_s)
        n = self._Ad.shape[0]
        self._x = np.zeros(n)
        self._ax = np.zeros(n)
        self._bu = np.zeros(n)
        self._u = np.zeros(8)  # surge, sway, heave accelerations; tilt x, y forces; 3 rates
        self._y = np.zeros(8)
        self._pose_limiter = None
        if pose_limits is not None:
            limit_pose(np.zeros(6), pose_limits)  # checks them
            self._pose_limiter = SoftLimiter(pose_limits, self._knee)
        self._tilt = [0.0, 0.0]  # pitch, roll (rad): the rate-limited tilt
        self.pose = np.zeros(6)

    def reset(self) -> None:
        """Back to neutral with every filter at rest."""
        self._x[:] = 0.0
        self._y[:] = 0.0
        self._tilt[0] = self._tilt[1] = 0.0
        self.pose[:] = 0.0

    @property
    def tilt_rad(self) -> tuple[float, float]:
        """The tilt coordination's share of (roll, pitch) in rad."""
        return self._tilt[1], self._tilt[0]

    def step(self, f, omega) -> np.ndarray:
        """One host sample: specific force ``f`` (3,) in m/s^2 and body rates ``omega`` (3,)
        in rad/s, in ``input_axes``; returns the pose (6,) [m, m, m, rad, rad, rad]."""
        fx, fy, fz = float(f[0]), float(f[1]), float(f[2])
        wx, wy, wz = float(omega[0]), float(omega[1]), float(omega[2])
        if self._frd:
            fy, fz, wy, wz = -fy, -fz, -wy, -wz
        knee = self._knee
        pose = self.pose
        roll, pitch, yaw = float(pose[3]), float(pose[4]), float(pose[5])
        u = self._u
        # translational: the specific force in the base frame (optionally), gravity removed
        if self._inertial:
            ax, ay, az = _rotate(roll, pitch, yaw, fx, fy, fz)
        else:
            ax, ay, az = fx, fy, fz
        az -= self._g
        for i, a in enumerate((ax, ay, az)):
            ch = self._trans[i]
            u[i] = soft_limit(ch.gain * a, ch.input_limit_m_s2, knee)
        # tilt coordination: body-axis x and y specific force
        pt, rt = self._tilts
        u[3] = soft_limit(pt.gain * fx, pt.input_limit_m_s2, knee)
        u[4] = soft_limit(rt.gain * fy, rt.input_limit_m_s2, knee)
        # rotational: body rates, scaled and limited, to Euler-angle rates
        r0, r1, r2 = self._rots
        lim = self._rot_limits
        wx = soft_limit(r0.gain * wx, lim[0], knee)
        wy = soft_limit(r1.gain * wy, lim[1], knee)
        wz = soft_limit(r2.gain * wz, lim[2], knee)
        if self._euler:
            cg, sg = math.cos(yaw), math.sin(yaw)
            cb = max(math.cos(pitch), 1e-6)
            droll = (cg * wx - sg * wy) / cb
            u[5] = droll
            u[6] = sg * wx + cg * wy
            u[7] = wz - math.sin(pitch) * droll
        else:
            u[5], u[6], u[7] = wx, wy, wz
        # the linear filters, one ZOH step: x <- Ad x + Bd u, y = C x
        np.matmul(self._Ad, self._x, out=self._ax)
        np.matmul(self._Bd, u, out=self._bu)
        np.add(self._ax, self._bu, out=self._x)
        y = np.matmul(self._C, self._x, out=self._y)
        # tilt: the angles whose gravity vector matches the low-passed force, rate limited
        g = self._g
        s_roll = _clip(float(y[4]) / g, self._sin_max_tilt[1])
        roll_t = math.asin(s_roll)
        s_pitch = _clip(float(y[3]) / (g * math.cos(roll_t)), self._sin_max_tilt[0])
        pitch_t = -math.asin(s_pitch)
        tilt = self._tilt
        tilt[0] += _clip(pitch_t - tilt[0], self._tilt_step[0])
        tilt[1] += _clip(roll_t - tilt[1], self._tilt_step[1])
        pose[0] = y[0]
        pose[1] = y[1]
        pose[2] = y[2]
        pose[3] = y[5] + tilt[1]
        pose[4] = y[6] + tilt[0]
        pose[5] = y[7]
        if self._pose_limiter is not None:
            self._pose_limiter(pose, out=pose)
        return pose


def _clip(x: float, bound: float) -> float:
    return bound if x > bound else (-bound if x < -bound else x)


def _rotate(roll: float, pitch: float, yaw: float, x: float, y: float, z: float):
    """``R v`` for stewartd's ``R = Rx(roll) Ry(pitch) Rz(yaw)`` (platform to base frame)."""
    r = rotation_entries(math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                         math.cos(yaw), math.sin(yaw))
    return (r[0] * x + r[1] * y + r[2] * z,
            r[3] * x + r[4] * y + r[5] * z,
            r[6] * x + r[7] * y + r[8] * z)
