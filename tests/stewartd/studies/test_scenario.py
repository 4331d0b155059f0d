"""Scenarios (stewartd.studies.scenario): the built-ins, refusals that name the file and the key path,
the ramped profile; and the rig-config overrides (stewartd.rig.config.apply_overrides) that the
same command lines carry."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.errors import ConfigError
from stewartd.rig.config import apply_overrides
from stewartd.rig.loader import load_rig
from stewartd.rig.workspace import AXES
from stewartd.studies.scenario import (
    BUILT_IN,
    ScenarioError,
    check_rig,
    load_scenario,
    parse_scenario,
)

CONFIG = Path(__file__).resolve().parents[3] / "config"
MOTION_BED = CONFIG / "motion-bed.toml"

ROLL = """
[profile.roll]
amplitudes_deg = [1.0, 0.5]
frequencies_hz = [0.2, 0.6]
"""
VALID = "duration_s = 30.0\n" + ROLL


def write(tmp_path, text, name="scenario.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def sines(t, amps, freqs):
    return sum(a * math.sin(2 * math.pi * f * t) for a, f in zip(amps, freqs))


# ---------------------------------------------------------------------------------------------
# Built-ins

EXPECTED_AXES = {
    "paper-angular": ("roll", "pitch", "yaw"),
    "paper-translational": ("surge", "sway", "heave"),
    "paper-angular-heavy": ("roll", "pitch", "yaw"),
    "prototype-angular": ("roll", "pitch", "yaw"),
}


def test_the_built_ins_are_the_four_of_acceptance():
    assert set(BUILT_IN) == set(EXPECTED_AXES)


@pytest.mark.parametrize("name", BUILT_IN)
def test_built_in_loads_and_excites_its_axes(name):
    sc = load_scenario(name)
    assert sc.name == name
    assert sc.source == f"<built-in {name}>"
    assert sc.duration_s == 30.0
    axes = sc.excited_axes()
    assert tuple(axes) == EXPECTED_AXES[name]  # in AXES order, only those
    for a in axes:
        assert axes[a] == [0.2, 0.6]
    assert sc.rig == ("prototype" if name.startswith("prototype") else "motion-bed")
    assert sc.faults == []


def test_paper_angular_heavy_is_the_top_of_the_uncertainty_set():
    sc = load_scenario("paper-angular-heavy")
    assert sc.plant.mass_scale == 1.5
    assert sc.plant.inertia_scale == 1.5
    assert sc.plant.com_offset_m == (0.0, 0.0, 0.2)
    nominal = load_scenario("paper-angular").plant
    assert (nominal.mass_scale, nominal.inertia_scale, nominal.com_offset_m) == (1.0, 1.0, None)


def test_check_rig_refuses_a_scenario_for_another_rig(motion_bed, prototype):
    check_rig(load_scenario("paper-angular"), motion_bed)
    check_rig(load_scenario("prototype-angular"), prototype)
    with pytest.raises(ScenarioError, match=r"<built-in prototype-angular>: rig: .*'prototype'.*"
                                            r"'motion-bed'"):
        check_rig(load_scenario("prototype-angular"), motion_bed)


# ---------------------------------------------------------------------------------------------
# Refusals: the file and the key path

BAD = {
    "unknown key": (VALID + "[plant]\nmasss_scale = 2\n", "plant.masss_scale", "unknown key"),
    "wrong type (string)": ('duration_s = "30"\n' + ROLL, "duration_s", "30"),
    "wrong type (bool)": (VALID + "[plant]\nmass_scale = true\n", "plant.mass_scale", "True"),
    "non-positive": (VALID + "[plant]\nmass_scale = 0.0\n", "plant.mass_scale", "greater than"),
    "translation in degrees": (
        VALID + "[profile.heave]\namplitudes_deg = [1.0]\nfrequencies_hz = [0.2]\n",
        "profile.heave", "amplitudes_m, not amplitudes_deg"),
    "angle in metres": (
        "duration_s = 30.0\n[profile.yaw]\namplitudes_m = [0.01]\nfrequencies_hz = [0.2]\n",
        "profile.yaw", "amplitudes_deg, not amplitudes_m"),
    "both amplitude kinds": (
        "duration_s = 30.0\n[profile.roll]\namplitudes_m = [0.01]\namplitudes_deg = [1.0]\n"
        "frequencies_hz = [0.2]\n", "profile.roll.amplitudes_m", "exactly one"),
    "mismatched lengths": (
        "duration_s = 30.0\n[profile.roll]\namplitudes_deg = [1.0, 0.5]\nfrequencies_hz = [0.2]\n",
        "profile.roll.frequencies_hz", "1 frequencies for 2 amplitudes"),
    "mismatched phases": (VALID.replace("[0.2, 0.6]\n", "[0.2, 0.6]\nphases_deg = [0.0]\n"),
                          "profile.roll.phases_deg", "1 phases for 2 frequencies"),
    "unknown fault kind": (VALID + '[[faults]]\nat_s = 1.0\nkind = "lvdt_brake"\nleg = 1\n',
                           "faults[0].kind", "lvdt_brake"),
    "leg fault without leg": (VALID + '[[faults]]\nat_s = 1.0\nkind = "lvdt_break"\n',
                              "faults[0].leg", "needs the leg"),
    "leg out of range": (VALID + '[[faults]]\nat_s = 1.0\nkind = "valve_stuck"\nleg = 7\n',
                         "faults[0].leg", "7"),
    "second fault bad": (VALID + '[[faults]]\nat_s = 1.0\nkind = "supply_loss"\n'
                         '[[faults]]\nat_s = 2.0\nkind = "lvdt_stuck"\n',
                         "faults[1].leg", "needs the leg"),
    "noise burst without duration": (
        VALID + '[[faults]]\nat_s = 1.0\nkind = "noise_burst"\nrms_v = 0.1\n',
        "faults[0].duration_s", "duration_s > 0"),
    "no excited axis": ("duration_s = 30.0\n[profile]\n", "profile", "no axis is excited"),
    "no profile": ("duration_s = 30.0\n", "profile", "missing key"),
    "csv with sines": (VALID.replace("[profile.roll]", '[profile]\ncsv = "poses.csv"\n'
                                     '[profile.roll]'), "profile.csv", "roll"),
    "too few values": (VALID + "[plant]\ncom_offset_m = [0.0, 0.1]\n", "plant.com_offset_m[2]",
                       "too few values"),
    "float leg": (VALID + '[[faults]]\nat_s = 1.0\nkind = "lvdt_break"\nleg = 3.0\n',
                  "faults[0].leg", "integer"),
    "duration too long": ("duration_s = 7200.0\n" + ROLL, "duration_s", "3600"),
    "negative fault time": (VALID + '[[faults]]\nat_s = -1.0\nkind = "supply_loss"\n',
                            "faults[0].at_s", "greater than or equal"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenario_is_refused_naming_file_and_key_path(tmp_path, case):
    text, key, detail = BAD[case]
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    msg = str(info.value)
    line = next((ln for ln in msg.splitlines() if ln.startswith(f"{path}: {key}: ")), None)
    assert line is not None, msg
    assert detail in line, msg
    assert isinstance(info.value, ValueError)  # callers that catch ValueError keep working


def test_a_valid_file_loads_and_is_named_after_it(tmp_path):
    path = write(tmp_path, VALID + '[[faults]]\nat_s = 12.0\nkind = "lvdt_break"\nleg = 3\n',
                 "my-run.toml")
    sc = load_scenario(str(path))
    assert sc.name == "my-run" and sc.source == str(path)
    assert sc.excited_axes() == {"roll": [0.2, 0.6]}
    assert sc.faults[0].leg == 3 and sc.faults[0].at_s == 12.0


def test_parse_scenario_names_its_source():
    with pytest.raises(ScenarioError, match=r"^<memory>: plant\.x: unknown key$"):
        parse_scenario({"duration_s": 1.0, "plant": {"x": 1},
                        "profile": {"roll": {"amplitudes_deg": [1.0], "frequencies_hz": [1.0]}}},
                       "<memory>")


def test_toml_syntax_error_is_refused_naming_the_path(tmp_path):
    path = write(tmp_path, "duration_s = = 30\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    assert str(info.value).startswith(f"{path}: not valid TOML")
    assert "line 1" in str(info.value)  # tomllib's position


def test_missing_file_is_refused_naming_the_path(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    msg = str(info.value)
    assert msg.startswith(f"{path}: no such scenario file")
    for name in BUILT_IN:  # and says what the built-ins are
        assert name in msg


def test_a_misspelt_built_in_is_refused():
    with pytest.raises(ScenarioError, match="paper-angluar: no such scenario file"):
        load_scenario("paper-angluar")


# ---------------------------------------------------------------------------------------------
# The profile


@pytest.fixture(scope="module")
def angular_profile():
    return load_scenario("paper-angular").build_profile(ramp_s=2.0)


def test_profile_lasts_duration_plus_ramp_and_starts_and_ends_at_rest(angular_profile):
    prof = angular_profile
    assert prof.duration_s == 30.0 + 2.0
    pose, rate, accel = prof.evaluate(np.array([0.0, prof.duration_s]))
    # the ramp window and its first two derivatives are exactly 0 at both ends (smoothstep)
    for x in (pose, rate, accel):
        np.testing.assert_array_equal(x, np.zeros((2, 6)))
    # and moves in between
    mid = prof.evaluate(np.array([1.0, 31.0, 10.3]))[0]
    assert np.abs(mid[:, 3:]).min() > 0


def test_roll_at_10_s_is_the_unramped_sum_of_sines(angular_profile):
    pose, rate, accel = angular_profile.evaluate(10.0)
    hand = math.radians(math.sin(0.2 * 2 * math.pi * 10) + 0.5 * math.sin(0.6 * 2 * math.pi * 10))
    assert pose[0, 3] == pytest.approx(hand, abs=1e-12)  # rounding of sin near 4 pi and 12 pi
    # 10 s is a zero crossing of both sines: the rate is where the value shows
    hand_rate = math.radians(2 * math.pi * (0.2 * math.cos(4 * math.pi) + 0.5 * 0.6 * math.cos(
        12 * math.pi)))
    assert rate[0, 3] == pytest.approx(hand_rate, rel=1e-12)
    np.testing.assert_array_equal(pose[0, :3], 0.0)  # the translations are not excited


@settings(max_examples=80, deadline=None, derandomize=True)
@given(t=st.floats(2.0, 30.0))
def test_profile_between_the_ramps_is_the_unramped_sum_of_sines(angular_profile, t):
    pose, rate, accel = angular_profile.evaluate(t)
    amps = (math.radians(1.0), math.radians(0.5))
    omega = (2 * math.pi * 0.2, 2 * math.pi * 0.6)
    q = sum(a * math.sin(w * t) for a, w in zip(amps, omega))
    qd = sum(a * w * math.cos(w * t) for a, w in zip(amps, omega))
    qdd = -sum(a * w * w * math.sin(w * t) for a, w in zip(amps, omega))
    # the window is exactly 1 on [ramp_s, duration_s]; sin of the same argument formed two
    # ways: ulps of the 2*pi*f*t argument (~1e-15 rad at 30 s)
    for axis in (3, 4, 5):
        assert pose[0, axis] == pytest.approx(q, abs=1e-12)
        assert rate[0, axis] == pytest.approx(qd, abs=1e-12)
        assert accel[0, axis] == pytest.approx(qdd, abs=1e-12)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(t=st.one_of(st.floats(0.0, 2.0), st.floats(30.0, 32.0)))
def test_profile_in_the_ramps_is_scaled_down(angular_profile, t):
    pose = angular_profile.evaluate(t)[0]
    q = math.radians(sines(t, (1.0, 0.5), (0.2, 0.6)))
    assert abs(pose[0, 3]) <= abs(q) + 1e-15  # 0 <= w <= 1


def test_translational_profile_is_in_metres():
    prof = load_scenario("paper-translational").build_profile(ramp_s=2.0)
    t = 12.345
    pose = prof.evaluate(t)[0][0]
    hand = sines(t, (0.02, 0.01), (0.2, 0.6))
    np.testing.assert_allclose(pose[:3], hand, rtol=1e-12)  # ulps of the sines
    np.testing.assert_array_equal(pose[3:], 0.0)
    assert AXES[:3] == ("surge", "sway", "heave")


def test_phases_are_given_in_degrees(tmp_path):
    text = VALID.replace("[0.2, 0.6]\n", "[0.2, 0.6]\nphases_deg = [90.0, -30.0]\n")
    prof = load_scenario(str(write(tmp_path, text))).build_profile(ramp_s=2.0)
    t = 7.7
    hand = math.radians(math.sin(0.4 * math.pi * t + math.pi / 2)
                        + 0.5 * math.sin(1.2 * math.pi * t - math.pi / 6))
    assert prof.evaluate(t)[0][0, 3] == pytest.approx(hand, abs=1e-12)  # ulps of the sines


def test_build_profile_duration_override(tmp_path):
    sc = load_scenario(str(write(tmp_path, VALID)))
    assert sc.build_profile(ramp_s=1.0, duration_s=10.0).duration_s == 11.0


# ---------------------------------------------------------------------------------------------
# Rig overrides (apply_overrides, load_rig(..., overrides))


def motion_bed_doc():
    return tomllib.loads(MOTION_BED.read_text(encoding="utf-8"))


def test_override_sets_values_of_each_toml_kind():
    rig = load_rig(MOTION_BED, overrides=["controller.kp_n_m=2e6", 'controller.name="pd"',
                                          "uncertainty.mass_scale=[0.9, 1.1]",
                                          "loop.rate_hz = 500"])
    assert rig.controller.kp_n_m == 2e6
    assert rig.controller.name == "pd"
    assert rig.uncertainty.mass_scale == (0.9, 1.1)
    assert rig.loop.rate_hz == 500.0
    assert load_rig(MOTION_BED).controller.kp_n_m == 1.5e6  # the file is untouched


def test_apply_overrides_sets_the_value_in_the_document():
    doc = apply_overrides(motion_bed_doc(), ["payload.mass_kg=2500.0"], "src")
    assert doc["payload"]["mass_kg"] == 2500.0
    assert doc["payload"]["inertia_kg_m2"] == [2000.0, 2000.0, 4000.0]  # neighbours kept


@pytest.mark.parametrize("item, key, reason", [
    ("nosuch.kp_n_m=1", "nosuch.kp_n_m", "unknown section in override"),
    ("payload.mass_kg.x=1", "payload.mass_kg.x", "unknown section in override"),
    ("controller.kp_n_m", "controller.kp_n_m", "an override is KEY=VALUE"),
    ("=3", "", "an override is KEY=VALUE"),
    ("controller.name=pd", "controller.name", "is not a TOML value"),
])
def test_apply_overrides_refuses(item, key, reason):
    with pytest.raises(ConfigError) as info:
        apply_overrides(motion_bed_doc(), [item], "src.toml")
    err = info.value
    assert err.path == "src.toml"
    assert len(err.problems) == 1
    assert err.problems[0][0] == key
    assert reason in err.problems[0][1]
    assert str(err).startswith(f"src.toml: {key}: " if key else "src.toml: ")


def test_apply_overrides_reports_every_bad_override_at_once():
    with pytest.raises(ConfigError) as info:
        apply_overrides(motion_bed_doc(), ["a.b=1", "no-equals", "controller.eps=0.1"], "s")
    assert [k for k, _ in info.value.problems] == ["a.b", "no-equals"]


@pytest.mark.parametrize("item, key", [
    ("payload.mass_kg=-1", "payload.mass_kg"),
    ("controller.kpp_n_m=1", "controller.kpp_n_m"),  # an unknown key in a known section
    ("uncertainty.mass_scale=[1.1, 1.5]", "uncertainty.mass_scale"),  # not the nominal 1
    ('estimator.kind="kalman"', "estimator.kind"),
])
def test_the_overridden_rig_is_validated(item, key):
    with pytest.raises(ConfigError) as info:
        load_rig(MOTION_BED, overrides=[item])
    assert key in [k for k, _ in info.value.problems]
    assert f"{MOTION_BED}: {key}: " in str(info.value)
