"""Loading a rig file: the schema's validation (:mod:`stewartd.rig.config`) and then the
checks that need the rig's mathematics (:func:`validate_rig`: neutral heights, a singular
neutral pose, the nominal inside its uncertainty ranges).

Above both the schema and the mathematics, so that the schema imports none of it
(``stewartd.rig.load_rig`` is this module's :func:`load_rig`). A problem raises one
:class:`~stewartd.errors.ConfigError` naming the source, the key path and the reason of each.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from stewartd.errors import ConfigError
from stewartd.rig.config import (
    TOO_DEEP,
    RigConfig,
    apply_overrides,
    read_rig_text,
    validation_problems,
)
from stewartd.rig.geometry import neutral_heights_m
from stewartd.rig.kinematics import jacobian


def validate_rig(rig: RigConfig) -> list[tuple[str, str]]:
    """Checks that span sections and need the rig's mathematics. Returns (key_path, reason)."""

    problems: list[tuple[str, str]] = []
    base, plat = rig.joints_m
    heights = neutral_heights_m(base, plat, rig.legs.neutral_length_m)
    if not np.all(np.isfinite(heights)):
        bad = [i + 1 for i in range(6) if not np.isfinite(heights[i])]
        problems.append(("legs.neutral_length_m",
                         f"{rig.legs.neutral_length_m:g} m is shorter than the horizontal distance "
                         f"between the joints of leg(s) {bad}: no neutral pose exists"))
        return problems
    if np.ptp(heights) > 1e-6:
        problems.append(("geometry",
                         f"the joints give unequal neutral heights {np.round(heights, 6).tolist()} m "
                         f"for neutral_length_m {rig.legs.neutral_length_m:g} m: all six legs must "
                         f"reach the neutral length at one height"))
        return problems
    if heights[0] <= 0:
        problems.append(("legs.neutral_length_m", "the neutral platform would sit below the base"))
        return problems
    J = jacobian(rig, np.zeros(6))
    sv = np.linalg.svd(J, compute_uv=False)
    cond = sv[0] / sv[-1] if sv[-1] > 0 else math.inf
    if not cond <= rig.workspace.max_condition_number:
        problems.append(("geometry",
                         f"the joints make the neutral pose singular: condition number of J is "
                         f"{cond:.3g}, above workspace.max_condition_number "
                         f"{rig.workspace.max_condition_number:g}"))
    pay, unc = rig.payload, rig.uncertainty
    for axis, key in enumerate(("com_offset_x_m", "com_offset_y_m", "com_offset_z_m")):
        lo, hi = getattr(unc, key)
        if not lo <= pay.com_offset_m[axis] <= hi:
            problems.append((f"uncertainty.{key}",
                             f"range [{lo:g}, {hi:g}] m does not contain the nominal "
                             f"payload.com_offset_m[{axis}] = {pay.com_offset_m[axis]:g} m"))
    for key in ("mass_scale", "inertia_scale"):
        lo, hi = getattr(unc, key)
        if not lo <= 1.0 <= hi:
            problems.append((f"uncertainty.{key}",
                             f"range [{lo:g}, {hi:g}] does not contain the nominal scale 1"))
    for key in ("bulk_modulus_pa", "dead_volume_m3"):
        lo, hi = getattr(unc, key)
        nominal = getattr(rig.hydraulics, key)
        if not lo <= nominal <= hi:
            problems.append((f"uncertainty.{key}",
                             f"range [{lo:g}, {hi:g}] does not contain the nominal "
                             f"hydraulics.{key} = {nominal:g}"))
    return problems



def parse_rig(data: dict[str, Any], source: str = "<config>") -> RigConfig:
    """Validate a parsed TOML document. Raises :class:`ConfigError` naming ``source``."""
    try:
        rig = RigConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(source, validation_problems(err)) from None
    except RecursionError:
        raise ConfigError(source, [("", TOO_DEEP)]) from None
    problems = validate_rig(rig)
    if problems:
        raise ConfigError(source, problems)
    return rig



def load_rig(path: str | Path, overrides: list[str] | None = None) -> RigConfig:
    """Read and validate a rig configuration file, with optional ``key.path=VALUE`` overrides.

    Raises :class:`ConfigError` (a ``ValueError``) naming the file, and for each problem the key
    path and the reason; a TOML syntax error names the line and column, a file that is not UTF-8
    the offending byte (:func:`read_rig_text`). Users and groups are not looked up here
    (:func:`system_problems`).
    """
    path = Path(path)
    return rig_from_text(read_rig_text(path), str(path), overrides)


def rig_from_text(text: str, source: str, overrides: list[str] | None = None) -> RigConfig:
    """A rig from the text of a rig file (what :func:`load_rig` does once it has read the file;
    a sweep's workers get the text, not the path). Problems name ``source``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(source, [("", f"not valid TOML: {err}")]) from None
    except RecursionError:
        raise ConfigError(source, [("", TOO_DEEP)]) from None
    if overrides:
        data = apply_overrides(data, overrides, source)
    return parse_rig(data, source)
