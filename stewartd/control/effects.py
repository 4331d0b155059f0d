"""Special-effect overlays added to the cueing's pose: sines and band-limited noise.

:class:`Effects` sums, each sample, a pose offset ``[m, m, m, rad, rad, rad]`` (stewartd's
axes, :mod:`stewartd.control.cueing`) from

* up to :data:`MAX_SINES` sines (:class:`SineEffect`): ``A_i sin(2 pi f t + phi)`` per axis;
  the phase is computed from the sample count, ``2 pi frac(f dt k)``, so it never drifts;
* band-limited noise (:class:`NoiseEffect`: buffet, road rumble): independent white Gaussian
  noise per axis (a seeded ``numpy.random.Generator``) through a Butterworth band-pass
  (second order at each edge, ``scipy.signal.butter``: the bilinear transform with the edges
  prewarped, so the -3 dB points are ``low_hz`` and ``high_hz`` exactly), scaled so that its
  stationary RMS is the configured one per axis (the filter's noise gain from the discrete
  Lyapunov equation, computed once).

Each effect has its own amplitude limit per axis (the soft limiter of
:func:`stewartd.control.cueing.soft_limit`, applied to the effect before its fade) and its own
fade: a raised cosine ``g = (1 - cos(pi u)) / 2`` with ``u`` moving by ``dt / fade_s`` a sample
towards 1 (enabled) or 0 (disabled), so a fade reversed half-way carries on from where it is
and the gain never changes by more than ``pi dt / (2 fade_s)`` in a sample. An effect enabled
in the config fades in from zero at the start.

The sum of the effects is limited by the effects' own limits only; the cueing's
:func:`~stewartd.control.cueing.limit_pose` on the sum with the cueing's pose, and the
supervisor after it, keep the platform in its workspace.

Pure: numpy and scipy, no I/O, clock or logging; ``dt_s`` is given.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_discrete_lyapunov
from scipy.signal import butter

from stewartd.control.cueing import SoftLimiter

# the overlays' config models are the rig file's ([host.effects]); here for the module's users
from stewartd.rig.config import MAX_NOISES, MAX_SINES, EffectsConfig, NoiseEffect, SineEffect  # noqa: F401


def _si(m3, deg3) -> np.ndarray:
    return np.array([*m3, *(math.radians(d) for d in deg3)], dtype=float)


def noise_filter(effect: NoiseEffect, dt_s: float):
    """The band-pass as one state-space system ``(A, B, C, D)`` and its noise gain.

    ``scipy.signal.butter`` gives second-order sections; each section's direct form II
    transposed (``y = b0 x + z0``, ``z0' = b1 x - a1 y + z1``, ``z1' = b2 x - a2 y``) is a
    two-state system, and the cascade of them is block lower-triangular: well conditioned
    even for a band far below the sample rate, which a companion form of the whole
    polynomial is not. The noise gain is the stationary output variance for unit-variance
    white input, ``C P C^T + D^2`` with ``P = A P A^T + B B^T``.
    """
    sos = butter(2, [effect.low_hz, effect.high_hz], btype="bandpass", fs=1.0 / dt_s,
                 output="sos")
    n = 2 * len(sos)
    A, B, C, D = np.zeros((n, n)), np.zeros(n), np.zeros(n), 1.0
    # (C, D): the cascade so far as an output of (state, input); a section's input is it
    for s, (b0, b1, b2, _, a1, a2) in enumerate(sos):
        i = 2 * s
        # z0' = z1 + (b1 - a1 b0) x - a1 z0,  z1' = (b2 - a2 b0) x - a2 z0, x = C z + D w
        A[i, :] += (b1 - a1 * b0) * C
        A[i + 1, :] += (b2 - a2 * b0) * C
        A[i, i] += -a1
        A[i, i + 1] += 1.0
        A[i + 1, i] += -a2
        B[i] = (b1 - a1 * b0) * D
        B[i + 1] = (b2 - a2 * b0) * D
        # y = b0 x + z0
        C = b0 * C
        C[i] += 1.0
        D = b0 * D
    P = solve_discrete_lyapunov(A, np.outer(B, B))
    return A, B, C, D, float(C @ P @ C + D * D)


class Effects:
    """The overlays of ``config`` at sample period ``dt_s``; ``step()`` once per sample.

    The returned offset is the object's own buffer, overwritten by the next step: copy it to
    keep it.
    """

    def __init__(self, config: EffectsConfig, dt_s: float):
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s: a positive finite sample period expected, got {dt_s!r}")
        self.config = config
        self.dt_s = float(dt_s)
        self._knee = config.soft_knee
        nyquist = 0.5 / self.dt_s
        tops = ([("sines", i, "frequency_hz", e.frequency_hz) for i, e in enumerate(config.sines)]
                + [("noises", i, "high_hz", e.high_hz) for i, e in enumerate(config.noises)])
        for kind, i, field, top in tops:
            if top >= nyquist:
                raise ValueError(f"{kind}[{i}].{field}: {top:g} Hz is not below the "
                                 f"Nyquist frequency {nyquist:g} Hz of dt_s {dt_s:g} s")
        self._effects = (*config.sines, *config.noises)
        self._index = {e.name: i for i, e in enumerate(self._effects)}
        n = len(self._effects)
        self._limits = np.array([_si(e.limit_m, e.limit_deg) for e in self._effects]).reshape(n, 6)
        self._du = np.array([self.dt_s / e.fade_s for e in self._effects])
        self._initial = np.array([e.enabled for e in self._effects], dtype=bool)
        # sines
        ns = len(config.sines)
        self._ns = ns
        self._f_dt = np.array([s.frequency_hz * self.dt_s for s in config.sines])
        self._phase = np.array([math.radians(s.phase_deg) for s in config.sines])
        self._amp = np.array([_si(s.amplitude_m, s.amplitude_deg)
                              for s in config.sines]).reshape(ns, 6)
        self._arg = np.zeros(ns)
        # noises: band-pass sections, a scale per axis, a generator each
        self._filters, self._scale = [], []
        for e in config.noises:
            A, B, C, D, noise_gain = noise_filter(e, self.dt_s)
            self._filters.append((A, B[:, None].copy(), C, D))
            self._scale.append(_si(e.rms_m, e.rms_deg) / math.sqrt(noise_gain))
        self._white = np.zeros(6)
        self._raw = np.zeros((n, 6))
        self._limited = np.zeros((n, 6))
        self._gains = np.zeros(n)
        self._limiter = SoftLimiter(self._limits, self._knee)
        self.offset = np.zeros(6)
        self.reset()

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._index)

    def reset(self) -> None:
        """Back to the start: time zero, the generators reseeded, the filters at rest, every
        fade at zero and each effect enabled as in the config."""
        self._k = 0
        self._u = np.zeros(len(self._effects))
        self._target = self._initial.copy()
        self._rngs = [np.random.default_rng(e.seed) for e in self.config.noises]
        self._z = [np.zeros((len(f[0]), 6)) for f in self._filters]
        self._az = [np.zeros((len(f[0]), 6)) for f in self._filters]
        self._signed_du = np.where(self._target, self._du, -self._du)
        self.offset[:] = 0.0

    def _find(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no effect named {name!r} (effects: {', '.join(self._index)})") \
                from None

    def set_enabled(self, name: str, enabled: bool) -> None:
        """Fade effect ``name`` in (``enabled``) or out, from wherever its fade is."""
        i = self._find(name)
        self._target[i] = bool(enabled)
        self._signed_du[i] = self._du[i] if enabled else -self._du[i]

    def enable(self, name: str) -> None:
        self.set_enabled(name, True)

    def disable(self, name: str) -> None:
        self.set_enabled(name, False)

    def fade_gain(self, name: str) -> float:
        """The fade's gain in [0, 1] on effect ``name`` at the last step."""
        u = float(self._u[self._find(name)])
        return 0.5 * (1.0 - math.cos(math.pi * u))

    def step(self) -> np.ndarray:
        """The effects' summed pose offset (6,) [m, m, m, rad, rad, rad] at this sample."""
        u = self._u
        u += self._signed_du
        np.clip(u, 0.0, 1.0, out=u)
        raw = self._raw
        ns = self._ns
        if ns:
            arg = self._arg
            np.multiply(self._f_dt, self._k, out=arg)
            np.mod(arg, 1.0, out=arg)
            arg *= 2 * math.pi
            arg += self._phase
            np.sin(arg, out=arg)
            np.multiply(arg[:, None], self._amp, out=raw[:ns])
        for j, (A, B, C, D) in enumerate(self._filters):
            w = self._rngs[j].standard_normal(out=self._white)
            w *= self._scale[j]
            z, az = self._z[j], self._az[j]
            y = np.matmul(C, z, out=raw[ns + j])  # y = C z + D w, then z <- A z + B w
            y += D * w
            np.matmul(A, z, out=az)
            np.multiply(B, w, out=z)
            z += az
        self._k += 1
        limited = self._limiter(raw, out=self._limited)
        gains = self._gains
        np.multiply(u, math.pi, out=gains)
        np.cos(gains, out=gains)
        np.subtract(1.0, gains, out=gains)
        gains *= 0.5
        np.matmul(gains, limited, out=self.offset)
        return self.offset
