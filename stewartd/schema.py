"""The rig file's shared field types and the sections that more than one layer reads.

At the ground, like :mod:`stewartd.errors`: importable from anywhere. The rig file's schema
(:mod:`stewartd.rig.config`) builds its sections from these types; the Moog mode's envelope
(``[host.moog]``, :class:`MoogEnvelope`) is also the data :mod:`stewartd.interfaces.moog` maps
the base's DOF with, and ``interfaces`` may not import ``rig``. Pydantic models only: no
mathematics, no I/O.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

# ---------------------------------------------------------------------------------------------
# Shared field types: strict numbers (TOML integers are accepted where a float is expected,
# booleans and strings are not), finite, with the sign a physical quantity needs.

_F = dict(strict=True, allow_inf_nan=False)
Positive = Annotated[float, Field(gt=0, **_F)]
NonNegative = Annotated[float, Field(ge=0, **_F)]
Real = Annotated[float, Field(**_F)]
Fraction = Annotated[float, Field(ge=0, lt=1, **_F)]
PositiveInt = Annotated[int, Field(gt=0, strict=True)]
Vec3 = tuple[Real, Real, Real]
Angle3 = tuple[Real, Real, Real]


class _Section(BaseModel):
    """Base of every config section: unknown keys are errors, sections are immutable (numbers are
    strict through their field types)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


# ---------------------------------------------------------------------------------------------
# The Moog mode's envelope: [host.moog] (stewartd.interfaces.moog)

class MoogAxis(_Section):
    """One DOF of the base: its command limits ``low``..``high`` and its ``neutral`` value in
    the base's frame and units (rad, m; z down), and how it maps onto stewartd's axis:
    ``stewartd = scale * (base - neutral)`` in the base's axis direction, converted to
    stewartd's frame, ``+ offset`` (stewartd's units and frame)."""

    low: Real
    high: Real
    neutral: Real = 0.0
    scale: Annotated[float, Field(gt=0, le=10, strict=True, allow_inf_nan=False)] = 1.0
    offset: Real = 0.0

    @model_validator(mode="after")
    def _ordered(self) -> MoogAxis:
        if not self.low < self.high:
            raise ValueError(f"low {self.low:g} is not below high {self.high:g}")
        if not self.low <= self.neutral <= self.high:
            raise ValueError(f"neutral {self.neutral:g} is outside [{self.low:g}, {self.high:g}]")
        return self


#: the base's envelope as MCIS limits its commands (MOOG6DOF2000E.h), rad and m; heave with
#: the base's neutral offset for its software Rev E11 (Rev E16 takes heave about 0)
MCIS_HEAVE_NEUTRAL_M = -0.2286


def _axis(low, high, neutral=0.0):
    return MoogAxis(low=low, high=high, neutral=neutral)


class MoogEnvelope(_Section):
    """The base's envelope onto this rig's workspace. Defaults: the base's command limits as
    MCIS clamps them and scale 1 (a rig the base's size); a smaller rig scales its axes down.
    ``limits``: ``clamp`` (what the base's host does anyway, and the default) or ``refuse`` a
    command beyond an axis's limits. Every pose still goes through the supervisor's checks."""

    roll: MoogAxis = _axis(-0.50605, 0.50605)
    pitch: MoogAxis = _axis(-0.57585, 0.57585)
    heave: MoogAxis = _axis(-0.4572, 0.0, MCIS_HEAVE_NEUTRAL_M)
    surge: MoogAxis = _axis(-0.381, 0.381)
    yaw: MoogAxis = _axis(-0.50605, 0.50605)
    lateral: MoogAxis = _axis(-0.381, 0.381)
    limits: Literal["clamp", "refuse"] = "clamp"

    @property
    def axes(self) -> tuple[MoogAxis, ...]:
        return (self.roll, self.pitch, self.heave, self.surge, self.yaw, self.lateral)

    def neutral(self) -> tuple[float, ...]:
        """The base's DOF at stewartd's neutral pose (offsets 0): what a host sends at rest."""
        return tuple(a.neutral for a in self.axes)
