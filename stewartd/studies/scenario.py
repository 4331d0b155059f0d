"""Scenarios: what to run in SIL (profile, plant-side overrides, faults), from TOML.

A scenario file (or a built-in name: ``paper-angular``, ``paper-translational``,
``paper-angular-heavy``, ``prototype-angular``, shipped in ``stewartd/studies/scenarios/``)::

    duration_s = 30
    rig = "motion-bed"            # optional: refused on another rig
    [plant]                       # plant-side overrides; the controller keeps its nominal model
    mass_scale = 1.5              # also inertia_scale, com_offset_m, bulk_modulus_pa,
                                  # dead_volume_m3, friction_scale, valve_time_constant_scale,
                                  # supply_pa, sensor_noise_scale, extra_delay_samples
    [profile.roll]                # any of surge, sway, heave (amplitudes_m), roll, pitch, yaw (amplitudes_deg)
    amplitudes_deg = [1.0, 0.5]
    frequencies_hz = [0.2, 0.6]
    phases_deg = [0.0, 0.0]       # optional
    [profile.heave]               # or a smoothed step (C2, quintic) on an axis
    step_m = 0.05                 # step_deg for an angle
    step_at_s = 5.0
    step_rise_s = 1.0
    [profile]
    csv = "poses.csv"             # or: playback of a CSV of timed poses (instead of sines)
    [[faults]]
    at_s = 12.0
    kind = "lvdt_break"
    leg = 3

Unknown keys and bad values are refused with the file and the key path. The profile runs for
``duration_s`` after a ramp-in inside its first ``trajectory.ramp_s``; a ramp-out of
``trajectory.ramp_s`` follows, so the analysis window ``[5 s, duration_s]`` is untouched by it.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from stewartd.errors import StewartdError
from stewartd.files import open_regular
from stewartd.rig.config import validation_problems
from stewartd.rig.workspace import AXES
from stewartd.schema import NonNegative, Positive, Real

BUILT_IN = ("paper-angular", "paper-translational", "paper-angular-heavy", "prototype-angular")
_TRANSLATION = ("surge", "sway", "heave")


class ScenarioError(StewartdError, ValueError):
    """A scenario file or name that cannot be used; the message names the file and key path."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AxisSines(_Model):
    """One axis of a profile: a sum of sines, or a smoothed step (``step_m`` / ``step_deg`` at
    ``step_at_s``, rising over ``step_rise_s``)."""

    amplitudes_m: list[Real] | None = None
    amplitudes_deg: list[Real] | None = None
    frequencies_hz: list[Positive] | None = None
    phases_deg: list[Real] | None = None
    step_m: Real | None = None
    step_deg: Real | None = None
    step_at_s: NonNegative = 0.0
    step_rise_s: Positive = 1.0

    @property
    def is_step(self) -> bool:
        return self.step_m is not None or self.step_deg is not None

    @model_validator(mode="after")
    def _consistent(self):
        problems = []
        sines = self.amplitudes_m is not None or self.amplitudes_deg is not None or self.frequencies_hz is not None
        if self.is_step:
            if sines:
                problems.append("step_m: an axis takes either sines or a step, not both")
            if self.step_m is not None and self.step_deg is not None:
                problems.append("step_m: give exactly one of step_m and step_deg")
        else:
            amps = self.amplitudes_m if self.amplitudes_m is not None else self.amplitudes_deg
            if (self.amplitudes_m is None) == (self.amplitudes_deg is None):
                problems.append("amplitudes_m: give exactly one of amplitudes_m and amplitudes_deg")
            elif self.frequencies_hz is None:
                problems.append("frequencies_hz: missing key")
            elif amps is not None and len(amps) != len(self.frequencies_hz):
                problems.append(f"frequencies_hz: {len(self.frequencies_hz)} frequencies for "
                                f"{len(amps)} amplitudes")
            if (self.phases_deg is not None and self.frequencies_hz is not None
                    and len(self.phases_deg) != len(self.frequencies_hz)):
                problems.append(f"phases_deg: {len(self.phases_deg)} phases for "
                                f"{len(self.frequencies_hz)} frequencies")
        if problems:
            raise ValueError("\n".join(problems))
        return self


class ProfileSpec(_Model):
    surge: AxisSines | None = None
    sway: AxisSines | None = None
    heave: AxisSines | None = None
    roll: AxisSines | None = None
    pitch: AxisSines | None = None
    yaw: AxisSines | None = None
    csv: str | None = None

    @model_validator(mode="after")
    def _one_kind(self):
        sines = [a for a in AXES if getattr(self, a) is not None]
        if self.csv is not None and sines:
            raise ValueError("csv: a CSV profile cannot be combined with sines on "
                             + ", ".join(sines))
        if self.csv is None and not sines:
            raise ValueError("no axis is excited: give [profile.<axis>] sines or profile.csv")
        for a in sines:
            spec = getattr(self, a)
            if a in _TRANSLATION:
                if spec.amplitudes_deg is not None:
                    raise ValueError(f"{a}: a translation takes amplitudes_m, not amplitudes_deg")
                if spec.step_deg is not None:
                    raise ValueError(f"{a}: a translation takes step_m, not step_deg")
            else:
                if spec.amplitudes_m is not None:
                    raise ValueError(f"{a}: an angle takes amplitudes_deg, not amplitudes_m")
                if spec.step_m is not None:
                    raise ValueError(f"{a}: an angle takes step_deg, not step_m")
        return self


class PlantSpec(_Model):
    mass_scale: Positive = 1.0
    inertia_scale: Positive = 1.0
    com_offset_m: tuple[Real, Real, Real] | None = None
    bulk_modulus_pa: Positive | None = None
    dead_volume_m3: Positive | None = None
    friction_scale: Positive = 1.0
    valve_time_constant_scale: Positive = 1.0
    supply_pa: Positive | None = None
    sensor_noise_scale: NonNegative = 1.0
    extra_delay_samples: Annotated[int, Field(ge=0, le=100, strict=True)] = 0


class FaultSpec(_Model):
    at_s: NonNegative
    kind: Literal["lvdt_break", "lvdt_stuck", "valve_stuck", "supply_loss", "noise_burst",
                  "board_read_error", "board_timeout"]
    leg: Annotated[int, Field(ge=1, le=6, strict=True)] | None = None
    offset_v: Real = 0.0
    duration_s: NonNegative = 0.0
    rms_v: NonNegative = 0.0

    @model_validator(mode="after")
    def _needs(self):
        if self.kind in ("lvdt_break", "lvdt_stuck", "valve_stuck") and self.leg is None:
            raise ValueError(f"leg: fault {self.kind} needs the leg (1-6)")
        if self.kind == "noise_burst" and not (self.duration_s > 0 and self.rms_v > 0):
            raise ValueError("duration_s: a noise_burst needs duration_s > 0 and rms_v > 0")
        if self.kind in ("board_read_error", "board_timeout") and not self.duration_s > 0:
            raise ValueError(f"duration_s: fault {self.kind} needs duration_s > 0")
        return self


class Scenario(_Model):
    duration_s: Annotated[float, Field(gt=0, le=3600, strict=True, allow_inf_nan=False)]
    description: str = ""
    rig: str | None = None
    plant: PlantSpec = PlantSpec()
    profile: ProfileSpec
    faults: list[FaultSpec] = []
    name: str = Field(default="", exclude=True)
    source: str = Field(default="", exclude=True)

    def excited_axes(self) -> dict[str, list[float]]:
        """Axis name -> its frequencies (Hz), for the sines; empty for a CSV profile."""
        return {a: list(getattr(self.profile, a).frequencies_hz) for a in AXES
                if getattr(self.profile, a) is not None and not getattr(self.profile, a).is_step}

    def plant_overrides(self):
        from hal.sil import PlantOverrides

        p = self.plant
        return PlantOverrides(**p.model_dump())

    def plant_faults(self):
        from hal.sil import Fault

        return tuple(Fault(f.kind, f.at_s, f.leg, f.offset_v, f.duration_s, f.rms_v)
                     for f in self.faults)

    def build_profile(self, ramp_s: float, duration_s: float | None = None,
                      files: dict[str, str] | None = None):
        """The pose profile: sines (or the CSV) for the duration, ramped in over its first
        ``ramp_s`` and out over ``ramp_s`` after it. ``files`` maps ``profile.csv`` to the file
        to read instead (the daemon's copy of a client's upload); without it a relative path is
        taken from the scenario file's folder (``stewartctl sim``, as the user who runs it)."""
        from stewartd.control import trajectory as tr

        total = (self.duration_s if duration_s is None else duration_s) + ramp_s
        if self.profile.csv is not None:
            path = Path(self.profile.csv)
            if files is not None:
                path = Path(files[self.profile.csv])
            elif not path.is_absolute() and self.source:
                path = Path(self.source).parent / path
            base = tr.CsvProfile.from_file(path)
            return tr.Ramped(base, ramp_s) if base.duration_s >= 2 * ramp_s else base
        axes, steps = {}, []
        for a in AXES:
            spec = getattr(self.profile, a)
            if spec is None:
                continue
            if spec.is_step:
                amp = spec.step_m if spec.step_m is not None else np.radians(spec.step_deg)
                steps.append(tr.StepProfile(a, amp, spec.step_at_s, spec.step_rise_s, total))
                continue
            amps = (np.array(spec.amplitudes_m) if spec.amplitudes_m is not None
                    else np.radians(spec.amplitudes_deg))
            phases = np.radians(spec.phases_deg) if spec.phases_deg is not None else np.zeros(len(amps))
            axes[a] = (amps, np.array(spec.frequencies_hz), phases)
        parts = ([tr.SineProfile(axes, total)] if axes else []) + steps
        return tr.Ramped(parts[0] if len(parts) == 1 else tr.SumProfile(parts), ramp_s)


def parse_scenario(data: dict, source: str, name: str = "") -> Scenario:
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as err:
        problems = validation_problems(err)
        raise ScenarioError("\n".join(f"{source}: {k}: {r}" if k else f"{source}: {r}"
                                      for k, r in problems)) from None
    return sc.model_copy(update={"name": name or Path(source).stem, "source": source})


#: the largest scenario TOML accepted from a request (and read from a file)
MAX_SCENARIO_BYTES = 48 * 1024


def parse_scenario_text(text: str, source: str, name: str = "") -> Scenario:
    """A scenario from TOML text: refused (ScenarioError naming ``source``) when it is too
    large, not TOML, nested too deeply for the parser, or not a valid scenario."""
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_SCENARIO_BYTES:
        raise ScenarioError(f"{source}: the scenario is {size} bytes, above the limit of "
                            f"{MAX_SCENARIO_BYTES} (a long profile goes in a CSV file)")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{source}: not valid TOML: {err}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: not a scenario: its TOML nests too deeply") from None
    try:
        return parse_scenario(data, source, name)
    except RecursionError:
        raise ScenarioError(f"{source}: not a scenario: its values nest too deeply") from None


def scenario_from_request(text: str) -> Scenario:
    """A ``run`` request's scenario: a built-in name, or the text of a scenario TOML."""
    if text in BUILT_IN:
        return load_scenario(text)
    if "\n" not in text and "=" not in text:
        raise ScenarioError(f"scenario {text[:60]!r} is neither a built-in name "
                            f"({', '.join(BUILT_IN)}) nor the text of a scenario TOML")
    return parse_scenario_text(text, "<run request>", "request")


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario TOML file."""
    if name_or_path in BUILT_IN:
        text = resources.files("stewartd.studies.scenarios").joinpath(f"{name_or_path}.toml").read_text()
        source = f"<built-in {name_or_path}>"
        return parse_scenario(tomllib.loads(text), source, name_or_path)
    path = Path(name_or_path)
    if not path.exists():
        raise ScenarioError(f"{name_or_path}: no such scenario file, and not a built-in "
                            f"scenario ({', '.join(BUILT_IN)})")
    try:
        with open_regular(path, "rb") as fh:  # a FIFO would block
            raw = fh.read()
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read: {err.strerror or err}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{path}: not UTF-8 text: byte 0x{raw[err.start]:02x} at offset "
                            f"{err.start}") from None
    return parse_scenario_text(text, str(path), path.stem)


def check_rig(scenario: Scenario, rig) -> None:
    if scenario.rig is not None and scenario.rig != rig.rig.name:
        raise ScenarioError(f"{scenario.source}: rig: scenario {scenario.name!r} is for rig "
                            f"{scenario.rig!r}, the configuration is {rig.rig.name!r}")

