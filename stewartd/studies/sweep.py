"""Robustness sweeps: the plant's uncertainty set, the matrix of cases over it, the verdict on
each case and the table, worst first. Pure data: running the cases is
:mod:`stewartd.runtime.sweep`'s.

A case is one point of the uncertainty set applied to the simulated plant only (the scenario's
``[plant]`` section): the controller keeps the rig file's nominal model and its design, as a
real rig's controller would. The set's axes:

==========================  =========================================  ======================
axis                        what it changes in the plant               range
==========================  =========================================  ======================
``mass_scale``              payload mass                               rig ``[uncertainty]``
``inertia_scale``           payload inertia                            rig ``[uncertainty]``
``com_x_m``, ``_y_m``,      payload centre of mass                     rig ``[uncertainty]``
``_z_m``
``bulk_modulus_scale``      oil bulk modulus, times the rig's          0.7 to 1.3
``dead_volume_m3``          dead volume of each chamber                rig ``[uncertainty]``
``friction_scale``          static, Coulomb and viscous friction       0.5 to 2
``valve_time_constant_scale``  the spool's time constant               0.8 to 1.2
``supply_sag``              the pump's set pressure, lowered by        0 to 0.15 of supply
``sensor_noise_scale``      LVDT and pressure transducer noise         1 to 3
``extra_delay_samples``     AD samples of delay on top of the rig's    0 to 1
==========================  =========================================  ======================

Designs: ``oat`` (the nominal plant, then each axis at each end with the others nominal: 2n+1
cases; what each parameter alone does), ``lhs`` (a seeded Latin hypercube of ``samples``
points over all axes at once, plus the nominal), ``corners`` (every combination of the ends:
2^n, 4096 with all twelve axes: the thousand-run sweep a cluster is for).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import product
from typing import TYPE_CHECKING

import numpy as np

from stewartd.errors import StewartdError

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig

DESIGNS = ("oat", "lhs", "corners")

#: the issue's targets across the sweep, at the scenario's highest frequency
AMPLITUDE_ERROR_LIMIT = 0.05


class SweepError(StewartdError, ValueError):
    """A sweep that cannot be built as asked (an unknown axis or design, a bad range)."""


@dataclass(frozen=True)
class Axis:
    name: str
    low: float
    high: float
    nominal: float
    integer: bool = False
    description: str = ""

    def value(self, u: float) -> float:
        """The value at ``u`` in [0, 1] of the range (an integer axis rounds)."""
        v = self.low + u * (self.high - self.low)
        return float(round(v)) if self.integer else float(v)


def uncertainty_axes(rig: RigConfig) -> list[Axis]:
    """The uncertainty set of ``rig``: its ``[uncertainty]`` box for the payload and the dead
    volume, the sweep's own ranges for the rest (module docstring)."""
    u, h, pay = rig.uncertainty, rig.hydraulics, rig.payload
    com = pay.com_offset_m
    return [
        Axis("mass_scale", *u.mass_scale, 1.0, description="payload mass x"),
        Axis("inertia_scale", *u.inertia_scale, 1.0, description="payload inertia x"),
        Axis("com_x_m", *u.com_offset_x_m, com[0], description="centre of mass x (m)"),
        Axis("com_y_m", *u.com_offset_y_m, com[1], description="centre of mass y (m)"),
        Axis("com_z_m", *u.com_offset_z_m, com[2], description="centre of mass z (m)"),
        Axis("bulk_modulus_scale", 0.7, 1.3, 1.0, description="bulk modulus x"),
        Axis("dead_volume_m3", *u.dead_volume_m3, h.dead_volume_m3, description="dead volume (m^3)"),
        Axis("friction_scale", 0.5, 2.0, 1.0, description="friction x"),
        Axis("valve_time_constant_scale", 0.8, 1.2, 1.0, description="spool time constant x"),
        Axis("supply_sag", 0.0, 0.15, 0.0, description="supply lowered by (fraction)"),
        Axis("sensor_noise_scale", 1.0, 3.0, 1.0, description="sensor noise x"),
        Axis("extra_delay_samples", 0, 1, 0, integer=True, description="extra AD delay (samples)"),
    ]


def select_axes(axes: list[Axis], names: list[str] | None) -> list[Axis]:
    if not names:
        return axes
    known = {a.name: a for a in axes}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SweepError(f"unknown uncertainty axis {', '.join(map(repr, unknown))}; known: "
                         f"{', '.join(known)}")
    return [known[n] for n in names]


def matrix(axes: list[Axis], design: str, samples: int = 20, seed: int = 0) -> list[dict]:
    """The cases of a design over ``axes`` (the others stay nominal): each a dict of axis
    values, the nominal case first where the design has one. ``samples`` is the Latin
    hypercube's size."""
    if design not in DESIGNS:
        raise SweepError(f"unknown design {design!r}; known: {', '.join(DESIGNS)}")
    nominal = {a.name: a.nominal for a in axes}
    if design == "oat":
        cases = [dict(nominal)]
        for a in axes:
            for end in (a.low, a.high):
                if end != a.nominal:
                    cases.append({**nominal, a.name: float(end)})
        return cases
    if design == "corners":
        return [{a.name: float(v) for a, v in zip(axes, ends)}
                for ends in product(*[(a.low, a.high) for a in axes])]
    if samples < 1:
        raise SweepError(f"a Latin hypercube needs at least one sample, got {samples}")
    rng = np.random.default_rng(seed)
    # one stratum per sample on every axis, the strata shuffled independently per axis
    u = (rng.permuted(np.tile(np.arange(samples), (len(axes), 1)), axis=1)
         + rng.uniform(size=(len(axes), samples))) / samples
    cases = [dict(nominal)]
    for k in range(samples):
        cases.append({a.name: a.value(float(u[i, k])) for i, a in enumerate(axes)})
    return cases


def plant_section(rig, case: dict) -> dict:
    """A case as a scenario's ``[plant]`` section (``stewartd.studies.scenario.PlantSpec``)."""
    h, pay = rig.hydraulics, rig.payload
    com = list(pay.com_offset_m)
    for i, k in enumerate(("com_x_m", "com_y_m", "com_z_m")):
        if k in case:
            com[i] = case[k]
    out = {"mass_scale": case.get("mass_scale", 1.0),
           "inertia_scale": case.get("inertia_scale", 1.0),
           "com_offset_m": tuple(float(c) for c in com),
           "bulk_modulus_pa": h.bulk_modulus_pa * case.get("bulk_modulus_scale", 1.0),
           "dead_volume_m3": case.get("dead_volume_m3", h.dead_volume_m3),
           "friction_scale": case.get("friction_scale", 1.0),
           "valve_time_constant_scale": case.get("valve_time_constant_scale", 1.0),
           "supply_pa": h.supply_pa * (1.0 - case.get("supply_sag", 0.0)),
           "sensor_noise_scale": case.get("sensor_noise_scale", 1.0),
           "extra_delay_samples": int(case.get("extra_delay_samples", 0))}
    return out


@dataclass
class Verdict:
    """What one case did against the sweep's targets."""

    amplitude_error: float  # worst excited axis (magnitude), at the highest frequency (NaN: not measured)
    phase_lag_deg: float
    min_cushion_margin_m: float
    faults: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.problems


def verdict(summary: dict, limit: float = AMPLITUDE_ERROR_LIMIT) -> Verdict:
    """A case's :func:`stewartd.runtime.sim.run_scenario` summary against the targets: no
    supervisor fault, no cushion contact, amplitude error at most ``limit`` at the highest
    frequency on every excited axis."""
    amp, lag = -math.inf, -math.inf
    for axis in ("surge", "sway", "heave", "roll", "pitch", "yaw"):
        if axis in summary:
            a = summary[axis]
            amp = max(amp, abs(float(a["amplitude_error"][-1])))  # short or over
            lag = max(lag, float(a["phase_lag_deg"][-1]))
    if amp == -math.inf:
        amp = lag = math.nan
    faults = list(dict.fromkeys(f["code"] for f in summary.get("faults", [])))  # once each
    problems = []
    if faults:
        problems.append("fault " + ", ".join(faults))
    margin = float(summary.get("min_cushion_margin_m", math.nan))
    if not margin > 0:
        problems.append(f"cushion contact ({margin * 1e3:.1f} mm)")
    if not amp <= limit:
        problems.append(f"amplitude error {amp:.1%} > {limit:.0%}" if amp == amp
                        else "no tracking figures")
    return Verdict(amp, lag, margin, faults, problems)


def worst_first(results: list[dict]) -> list[dict]:
    """Failed cases first, then by amplitude error, largest first (NaN counts as worst)."""
    def key(r):
        amp = r["amplitude_error"]
        return (r["passed"], -(math.inf if amp != amp else amp))
    return sorted(results, key=key)


def format_table(results: list[dict], axes: list[Axis], limit: int | None = None) -> str:
    """The table a terminal shows: one row per case, worst first, with what differs from the
    nominal plant."""
    nominal = {a.name: a.nominal for a in axes}
    lines = [f"{'controller':18s} {'amp err':>8s} {'lag deg':>8s} {'cushion mm':>10s}  "
             f"{'plant (what differs from nominal)':44s} verdict"]
    rows = worst_first(results)
    for r in rows[:limit] if limit else rows:
        diff = ", ".join(f"{k}={v:g}" for k, v in r["case"].items() if v != nominal.get(k))
        lines.append(f"{r['controller']:18s} {r['amplitude_error']:8.2%} {r['phase_lag_deg']:8.1f} "
                     f"{r['min_cushion_margin_m'] * 1e3:10.1f}  {diff or 'nominal':44s} "
                     f"{'ok' if r['passed'] else 'FAIL: ' + '; '.join(r['problems'])}")
    return "\n".join(lines)


def summary_by_controller(results: list[dict]) -> dict:
    """Per controller: cases, passed, the worst amplitude error and lag, the smallest
    cushion margin, the faults seen."""
    out: dict = {}
    for r in results:
        s = out.setdefault(r["controller"], {"cases": 0, "passed": 0, "worst_amplitude_error": 0.0,
                                             "worst_phase_lag_deg": -math.inf,
                                             "min_cushion_margin_m": math.inf, "faults": {}})
        s["cases"] += 1
        s["passed"] += bool(r["passed"])
        amp = r["amplitude_error"]
        s["worst_amplitude_error"] = max(s["worst_amplitude_error"], math.inf if amp != amp else amp)
        s["worst_phase_lag_deg"] = max(s["worst_phase_lag_deg"], r["phase_lag_deg"])
        s["min_cushion_margin_m"] = min(s["min_cushion_margin_m"], r["min_cushion_margin_m"])
        for f in r["faults"]:
            s["faults"][f] = s["faults"].get(f, 0) + 1
    return out
