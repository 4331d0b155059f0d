"""Tests of the rig configuration loader (stewartd.rig.config).

Every bad configuration is built from the shipped motion-bed file: parsed with ``tomllib``,
mutated as a dict, and written back as TOML to ``tmp_path / "bad.toml"`` with the small writer
below (``tomli_w`` is not installed), so that each test goes through ``load_rig`` end to end.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.errors import ConfigError
from stewartd.rig.config import (
    MAX_ID,
    MAX_RIG_FILE_BYTES,
    ParametricGeometry,
    RigConfig,
    permitted_ids,
    system_problems,
)
from stewartd.rig.kinematics import inverse
from stewartd.rig.loader import load_rig, parse_rig

REPO_ROOT = Path(__file__).resolve().parents[3]
MOTION_BED = REPO_ROOT / "config" / "motion-bed.toml"
PROTOTYPE = REPO_ROOT / "config" / "prototype.toml"


# ---------------------------------------------------------------------------------------------
# Helpers


def _toml_value(v) -> str:
    if isinstance(v, bool):  # before int: bool is an int subclass
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest round-trip form, valid TOML (e.g. 1e-07, 2000.0)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def to_toml(doc: dict, _prefix: str = "") -> str:
    """A minimal dict-to-TOML writer: scalars and arrays, then (nested) tables."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in doc.items():
        if isinstance(v, dict):
            name = f"{_prefix}{k}"
            out += f"\n[{name}]\n" + to_toml(v, name + ".")
    return out


def motion_bed_data() -> dict:
    return tomllib.loads(MOTION_BED.read_text(encoding="utf-8"))


def _set(doc: dict, key_path: str, value) -> None:
    *parents, last = key_path.split(".")
    for p in parents:
        doc = doc[p]
    doc[last] = value


def _del(doc: dict, key_path: str) -> None:
    *parents, last = key_path.split(".")
    for p in parents:
        doc = doc[p]
    del doc[last]


def write_bad(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(to_toml(data), encoding="utf-8")
    return path


def load_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_rig(path)
    return info.value


def assert_names(err: ConfigError, path: Path, key: str, reason_part: str | None = None,
                 prefix: bool = False) -> None:
    """The error names the file and the key path, in the message and in ``.problems``."""
    matching = [(k, r) for k, r in err.problems if (k.startswith(key) if prefix else k == key)]
    assert matching, f"no problem with key path {key!r}; got {err.problems}"
    assert err.path == str(path)
    text = str(err)
    assert str(path) in text
    assert any(f"{k}:" in text for k, _ in matching), f"key path missing from message: {text}"
    if reason_part is not None:
        assert any(reason_part in r for _, r in matching), (
            f"no reason mentions {reason_part!r}: {err.problems}")


def _singular_explicit_geometry() -> dict:
    # Platform joints directly above the base joints, both on the base circle: all six legs are
    # vertical at neutral, so every row of J is [0, 0, 1, p_y, -p_x, 0] and J has rank 3.
    base, _ = ParametricGeometry.model_validate(motion_bed_data()["geometry"]).joints_m()
    joints = base.T.tolist()
    return {"kind": "explicit", "base_joints_m": joints, "platform_joints_m": copy.deepcopy(joints)}


# ---------------------------------------------------------------------------------------------
# 1. The shipped configurations


def test_toml_writer_round_trips_motion_bed():
    data = motion_bed_data()
    assert tomllib.loads(to_toml(data)) == data


def test_writer_round_trip_loads(tmp_path):
    path = write_bad(tmp_path, motion_bed_data())  # unmodified: must load
    assert load_rig(path).payload.mass_kg == 2000.0


@pytest.mark.parametrize("path", [MOTION_BED, PROTOTYPE], ids=["motion-bed", "prototype"])
def test_shipped_config_loads(path):
    rig = load_rig(path)
    assert isinstance(rig, RigConfig)
    assert rig.neutral_height_m > 0
    # inverse kinematics of the neutral pose is a few float operations: rounding only
    np.testing.assert_allclose(inverse(rig, np.zeros(6)), rig.legs.neutral_length_m, atol=1e-12)


def test_motion_bed_values_in_si():
    rig = load_rig(MOTION_BED)
    assert rig.rig.name == "motion-bed"
    assert rig.payload.mass_kg == 2000.0
    assert rig.payload.inertia_kg_m2 == (2000.0, 2000.0, 4000.0)
    limits = rig.pose_limits.as_array()
    assert limits.shape == (6,)
    assert limits[0] == 0.320
    # the model converts with math.radians, the same operation: bit-exact
    assert limits[3] == math.radians(25.0)
    assert limits[4] == math.radians(25.0) and limits[5] == math.radians(25.0)
    # 2.67e-7 is a three-significant-figure hand value of 5e-4 / sqrt(35e5): 1 %
    assert rig.hydraulics.valve_flow_coefficient_m3_s_pa05 == pytest.approx(2.67e-7, rel=0.01)
    # 20 V over 2**12 steps is exact in binary floating point
    assert rig.io.ad_step_v == 20 / 4096
    # same product and quotient as the model computes: allow rounding only
    assert rig.force_scale_n_per_v == pytest.approx(110e5 * 4.418e-3 / 10, rel=1e-12)


def test_prototype_values_in_si():
    rig = load_rig(PROTOTYPE)
    assert rig.rig.name == "prototype"
    assert rig.payload.mass_kg == 500.0
    assert rig.legs.stroke_m == pytest.approx(0.4, abs=1e-12)  # 1.0 - 0.6 in floats
    assert rig.pose_limits.as_array()[3] == math.radians(25.0)  # same operation: bit-exact
    assert rig.io.ad_step_v == 20 / 4096  # exact in binary


def test_valid_explicit_geometry_matches_parametric(tmp_path):
    data = motion_bed_data()
    base, plat = ParametricGeometry.model_validate(data["geometry"]).joints_m()
    data["geometry"] = {"kind": "explicit", "base_joints_m": base.T.tolist(),
                        "platform_joints_m": plat.T.tolist()}
    path = tmp_path / "explicit.toml"
    path.write_text(to_toml(data), encoding="utf-8")
    explicit = load_rig(path)
    parametric = load_rig(MOTION_BED)
    assert explicit.geometry.kind == "explicit"
    # identical joint coordinates (repr round-trips floats): differences are rounding only
    np.testing.assert_allclose(inverse(explicit, np.zeros(6)), inverse(parametric, np.zeros(6)),
                               rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# 2. Bad configurations: (mutation, expected key path, reason substring or None, prefix match)

BAD_CASES = [
    pytest.param(lambda d: _set(d, "hydraulics.supply_bar", 110.0),
                 "hydraulics.supply_bar", "unknown key", False, id="unknown-key"),
    pytest.param(lambda d: _set(d, "geometry.base_radius_mm", 1200.0),
                 "geometry.base_radius_mm", "unknown key", False, id="unknown-key-in-geometry"),
    pytest.param(lambda d: _del(d, "legs.min_length_m"),
                 "legs.min_length_m", "missing key", False, id="missing-key"),
    pytest.param(lambda d: _del(d, "loop"), "loop", "missing key", False, id="missing-section"),
    pytest.param(lambda d: _set(d, "payload.mass_kg", "heavy"),
                 "payload.mass_kg", None, False, id="string-for-number"),
    pytest.param(lambda d: _set(d, "legs.max_length_m", True),
                 "legs.max_length_m", None, False, id="bool-for-number"),
    pytest.param(lambda d: _set(d, "io.ad_bits", True),
                 "io.ad_bits", None, False, id="bool-for-integer"),
    pytest.param(lambda d: _set(d, "controller.force_scale_n_per_v", "big"),
                 "controller.force_scale_n_per_v", None, False, id="string-for-optional-number"),
    pytest.param(lambda d: _set(d, "payload.mass_kg", 0),
                 "payload.mass_kg", None, False, id="zero-mass"),
    pytest.param(lambda d: _set(d, "payload.mass_kg", -5),
                 "payload.mass_kg", None, False, id="negative-mass"),
    pytest.param(lambda d: _set(d, "legs.neutral_length_m", 2.0),
                 "legs.neutral_length_m", "outside the stroke", False, id="neutral-outside-stroke"),
    pytest.param(lambda d: _set(d, "geometry", _singular_explicit_geometry()),
                 "geometry", "singular", False, id="singular-explicit-joints"),
    pytest.param(lambda d: _set(d, "uncertainty.mass_scale", [1.5, 0.75]),
                 "uncertainty.mass_scale", None, False, id="swapped-range"),
    pytest.param(lambda d: _set(d, "uncertainty.com_offset_z_m", [0.05, 0.2]),
                 "uncertainty.com_offset_z_m", None, False, id="nominal-outside-range"),
    pytest.param(lambda d: _set(d, "payload.mass_kg", math.nan),
                 "payload.mass_kg", None, False, id="nan-mass"),
    pytest.param(lambda d: _set(d, "legs.max_length_m", math.inf),
                 "legs.max_length_m", None, False, id="inf-length"),
    pytest.param(lambda d: _set(d, "payload.com_offset_m", [0.0, 0.0, math.nan]),
                 "payload.com_offset_m[2]", None, False, id="nan-in-vector"),
    pytest.param(lambda d: _set(d, "uncertainty.com_offset_x_m", [-math.inf, 0.1]),
                 "uncertainty.com_offset_x_m[0]", None, False, id="minus-inf-in-range"),
    pytest.param(lambda d: _set(d, "controller.force_scale_n_per_v", math.inf),
                 "controller.force_scale_n_per_v", None, False, id="inf-optional-number"),
    pytest.param(lambda d: _set(d, "payload.inertia_kg_m2", [1.0, 2.0]),
                 "payload.inertia_kg_m2", "too few values", True, id="list-too-short"),
    pytest.param(lambda d: _set(d, "payload.inertia_kg_m2", [1.0, 2.0, 3.0, 4.0]),
                 "payload.inertia_kg_m2", None, True, id="list-too-long"),
    pytest.param(lambda d: _set(d, "daemon.socket_mode", "0668"),
                 "daemon.socket_mode", None, False, id="socket-mode-not-octal"),
    pytest.param(lambda d: _set(d, "daemon.socket_mode", 660),
                 "daemon.socket_mode", None, False, id="socket-mode-number"),
    pytest.param(lambda d: _set(d, "daemon.permitted_groups", "motionlab"),
                 "daemon.permitted_groups", None, True, id="groups-not-a-list"),
    pytest.param(lambda d: _set(d, "loop.rt_priority", 120),
                 "loop.rt_priority", None, False, id="rt-priority-too-high"),
    pytest.param(lambda d: _set(d, "daemon.telemetry_block_cycles", 0),
                 "daemon.telemetry_block_cycles", None, False, id="zero-telemetry-block"),
    pytest.param(lambda d: _set(d, "daemon.max_clients_per_uid", 20),
                 "daemon.max_clients_per_uid", "above max_clients (16)", False,
                 id="per-uid-above-total"),
    pytest.param(lambda d: _set(d, "daemon.idle_timeout_s", 0.0),
                 "daemon.idle_timeout_s", None, False, id="zero-idle-timeout"),
    pytest.param(lambda d: _set(d, "daemon.max_clients", 1),
                 "daemon.max_clients", None, False, id="one-client"),
    pytest.param(lambda d: _set(d, "io.ad_channels", [*d["io"]["ad_channels"][:19], "lvdt7"]),
                 "io.ad_channels", "channel 19: unknown name 'lvdt7'", False, id="unknown-channel"),
    pytest.param(lambda d: _set(d, "io.ad_channels", [*d["io"]["ad_channels"], "a1"]),
                 "io.ad_channels", "'a1' appears twice", False, id="channel-twice"),
    pytest.param(lambda d: _set(d, "io.ad_channels", d["io"]["ad_channels"][:5]),
                 "io.ad_channels", "no channel for lvdt6", False, id="lvdt-missing"),
    pytest.param(lambda d: _set(d, "io.pressure_channels", 12),
                 "io.pressure_channels", "ad_channels has 14 pressures", False,
                 id="pressure-count-disagrees"),
]


def test_daemon_section_is_optional_with_safe_defaults(tmp_path):
    data = motion_bed_data()
    del data["daemon"]
    rig = parse_rig(data, "test")
    assert rig.daemon.socket_mode_bits == 0o660 and rig.daemon.permitted_users == ()
    # the connection limits default to what both rig files state
    for key in ("max_clients", "max_clients_per_uid", "idle_timeout_s", "frame_timeout_s",
                "lane_timeout_s", "max_upload_bytes"):
        assert getattr(rig.daemon, key) == getattr(load_rig(MOTION_BED).daemon, key), key
    assert load_rig(MOTION_BED).daemon.socket_mode_bits == 0o660


@pytest.mark.parametrize("mutate, key, reason_part, prefix", BAD_CASES)
def test_bad_config_rejected(tmp_path, mutate, key, reason_part, prefix):
    data = motion_bed_data()
    mutate(data)
    path = write_bad(tmp_path, data)
    err = load_error(path)
    assert_names(err, path, key, reason_part, prefix=prefix)


def test_several_problems_all_reported(tmp_path):
    data = motion_bed_data()
    _set(data, "hydraulics.supply_bar", 110.0)
    _del(data, "legs.min_length_m")
    _set(data, "payload.mass_kg", -5)
    path = write_bad(tmp_path, data)
    err = load_error(path)
    keys = {k for k, _ in err.problems}
    assert {"hydraulics.supply_bar", "legs.min_length_m", "payload.mass_kg"} <= keys
    for key in ("hydraulics.supply_bar", "legs.min_length_m", "payload.mass_kg"):
        assert_names(err, path, key)
    assert str(err).count(str(path)) >= 3  # one line per problem, each naming the file


def test_two_swapped_ranges_in_one_section_both_reported(tmp_path):
    data = motion_bed_data()
    _set(data, "uncertainty.mass_scale", [1.5, 0.75])
    _set(data, "uncertainty.inertia_scale", [1.5, 0.75])
    path = write_bad(tmp_path, data)
    err = load_error(path)
    keys = {k for k, _ in err.problems}
    assert {"uncertainty.mass_scale", "uncertainty.inertia_scale"} <= keys


def test_toml_syntax_error_names_file_and_line(tmp_path):
    text = MOTION_BED.read_text(encoding="utf-8").replace("mass_kg = 2000.0", "mass_kg = = 2000")
    assert "mass_kg = = 2000" in text
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    err = load_error(path)
    assert err.path == str(path)
    assert str(path) in str(err)
    assert "line" in str(err) and "column" in str(err)


def test_missing_file_names_path(tmp_path):
    path = tmp_path / "no-such-rig.toml"
    err = load_error(path)
    assert err.path == str(path)
    assert str(path) in str(err)
    assert err.problems and err.problems[0][0] == ""  # a file-level problem, no key path


# ---------------------------------------------------------------------------------------------
# 2b. Files that cannot be rig files: one file-level problem saying where, never a traceback


def _only_file_problem(err: ConfigError, path: Path) -> str:
    assert err.path == str(path)
    assert len(err.problems) == 1 and err.problems[0][0] == "", err.problems
    assert "\n" not in str(err) and str(err).startswith(f"{path}: ")
    return err.problems[0][1]


def test_not_utf8_names_byte_line_column_and_offset(tmp_path):
    # a Latin-1 e-acute in the description, as an editor set to Latin-1 saves it
    text = MOTION_BED.read_text(encoding="utf-8")
    lines = text.split("\n")
    row = next(i for i, line in enumerate(lines) if line.startswith("description = "))
    lines[row] = lines[row].replace("description = \"", "description = \"caf\u00e9 ", 1)
    data = "\n".join(lines).encode("latin-1")
    path = tmp_path / "bad.toml"
    path.write_bytes(data)
    offset = data.index(b"\xe9")
    column = len("description = \"caf") + 1
    reason = _only_file_problem(load_error(path), path)
    assert reason == (f"not UTF-8 text: byte 0xe9 at line {row + 1}, column {column} "
                      f"(offset {offset})")


def test_not_utf8_column_counts_characters(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_bytes(b'a = 1\nb = "\xc3\xa9\xc3\xa9" # \xff')  # two e-acute in UTF-8, then 0xff
    reason = _only_file_problem(load_error(path), path)
    # line 2 is `b = "éé" # ` (11 characters, 13 bytes) before the bad byte
    assert reason == "not UTF-8 text: byte 0xff at line 2, column 12 (offset 19)"


def test_utf16_file_is_not_utf8(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_bytes(MOTION_BED.read_text(encoding="utf-8").encode("utf-16"))  # BOM ff fe first
    assert _only_file_problem(load_error(path), path) == (
        "not UTF-8 text: byte 0xff at line 1, column 1 (offset 0)")


def test_byte_order_mark_is_named(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_bytes(b"\xef\xbb\xbf" + MOTION_BED.read_bytes())
    assert "byte-order mark" in _only_file_problem(load_error(path), path)


def test_not_toml_names_line_and_column(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("a = 1\nthis is not toml\n", encoding="utf-8")
    reason = _only_file_problem(load_error(path), path)
    assert reason.startswith("not valid TOML: ") and "line 2, column" in reason


@pytest.mark.parametrize("text", ["a = " + "[" * 5000 + "]" * 5000,
                                  "a = " + "{b = " * 5000 + "1" + "}" * 5000],
                         ids=["arrays", "inline-tables"])
def test_deep_nesting_is_one_problem(tmp_path, text):
    path = tmp_path / "deep.toml"
    path.write_text(text, encoding="utf-8")
    assert "nests too deeply" in _only_file_problem(load_error(path), path)


def test_deeply_nested_value_from_a_dict_is_reported_not_a_recursion_error():
    data = motion_bed_data()
    value = 1.0
    for _ in range(5000):
        value = [value]
    data["payload"]["mass_kg"] = value
    with pytest.raises(ConfigError) as info:
        parse_rig(data, "<deep>")
    assert [k for k, _ in info.value.problems] == ["payload.mass_kg"]
    assert len(str(info.value)) < 300  # the value is shown shortened


def test_deep_override_value_is_a_problem():
    with pytest.raises(ConfigError) as info:
        load_rig(MOTION_BED, ["payload.mass_kg=" + "[" * 5000 + "]" * 5000])
    assert info.value.problems[0][0] == "payload.mass_kg"
    assert "nests too deeply" in info.value.problems[0][1]


def test_oversized_file_refused_by_its_size_before_reading(tmp_path):
    path = tmp_path / "huge.toml"
    with open(path, "wb") as fh:
        fh.truncate(8 << 30)  # sparse: 8 GiB that reading whole would take a while and the memory
    # the message states the size, which only the check before reading knows (the bounded read
    # after it says "more than")
    assert _only_file_problem(load_error(path), path) == (
        f"the file is 8 GiB ({8 << 30} bytes), above the 1 MiB ({MAX_RIG_FILE_BYTES} bytes) "
        f"limit of a rig file")


def test_file_just_over_the_limit_refused_and_at_the_limit_read(tmp_path):
    text = MOTION_BED.read_text(encoding="utf-8")
    path = tmp_path / "padded.toml"
    padding = MAX_RIG_FILE_BYTES - len(text.encode("utf-8"))
    path.write_text(text + "#" * padding, encoding="utf-8")
    assert path.stat().st_size == MAX_RIG_FILE_BYTES
    assert load_rig(path).rig.name == "motion-bed"
    path.write_text(text + "#" * (padding + 1), encoding="utf-8")
    assert "above the 1 MiB" in _only_file_problem(load_error(path), path)


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="needs /dev/zero")
def test_endless_file_without_a_size_is_read_with_a_bound():
    path = Path("/dev/zero")  # st_size 0, never ends
    assert "more than 1 MiB" in _only_file_problem(load_error(path), path)


def test_directory_is_one_problem(tmp_path):
    assert "cannot read the file" in _only_file_problem(load_error(tmp_path), tmp_path)


# ---------------------------------------------------------------------------------------------
# 2c. [daemon] users and groups on this system: not part of loading, checked on demand

NO_USER = "no-such-user-stewartd-test"
NO_GROUP = "no-such-group-stewartd-test"


def _rig_with_daemon(**daemon) -> RigConfig:
    data = motion_bed_data()
    data["daemon"].update(daemon)
    return parse_rig(data, "<daemon>")


def test_unknown_user_and_group_load_but_are_system_problems():
    rig = _rig_with_daemon(permitted_users=["root", NO_USER], permitted_groups=[NO_GROUP, "root"],
                           socket_group=NO_GROUP)
    assert system_problems(rig) == [
        ("daemon.permitted_users[1]", f"no user {NO_USER!r} on this system"),
        ("daemon.permitted_groups[0]", f"no group {NO_GROUP!r} on this system"),
        ("daemon.socket_group", f"no group {NO_GROUP!r} on this system"),
    ]


def test_permitted_ids_raises_every_problem_naming_the_source():
    rig = _rig_with_daemon(permitted_users=[NO_USER], permitted_groups=[NO_GROUP])
    with pytest.raises(ConfigError) as info:
        permitted_ids(rig, "rig.toml")
    assert info.value.path == "rig.toml"
    assert [k for k, _ in info.value.problems] == ["daemon.permitted_users[0]",
                                                   "daemon.permitted_groups[0]"]
    assert (f"rig.toml: daemon.permitted_users[0]: no user {NO_USER!r} on this system"
            in str(info.value))


def test_unknown_socket_group_alone_stops_permitted_ids():
    with pytest.raises(ConfigError) as info:
        permitted_ids(_rig_with_daemon(socket_group=NO_GROUP))
    assert [k for k, _ in info.value.problems] == ["daemon.socket_group"]


def test_root_user_and_group_resolve():
    rig = _rig_with_daemon(permitted_users=["root"], permitted_groups=["root"], socket_group="root")
    assert system_problems(rig) == []
    assert permitted_ids(rig) == (frozenset({0}), frozenset({0}))


def test_numeric_ids_are_taken_as_ids_without_an_entry():
    # 4000000000: a valid id that no system gives an entry
    rig = _rig_with_daemon(permitted_users=["0", "4000000000", str(MAX_ID)],
                           permitted_groups=["4000000000"], socket_group="4000000001")
    assert system_problems(rig) == []
    assert permitted_ids(rig) == (frozenset({0, 4000000000, MAX_ID}), frozenset({4000000000}))


@pytest.mark.parametrize("name", [str(MAX_ID + 1), "1" * 30])
def test_numeric_id_out_of_range(name):
    rig = _rig_with_daemon(permitted_users=[name])
    assert system_problems(rig) == [("daemon.permitted_users[0]",
                                     f"user id {name} is out of range (at most {MAX_ID})")]


@pytest.mark.parametrize("name", ["-1", "\u0661\u0662", "12a", "a\u0000b"],
                         ids=["negative", "non-ascii-digits", "mixed", "nul"])
def test_names_that_are_not_numbers_or_users(name):
    rig = _rig_with_daemon(permitted_users=[name])
    assert system_problems(rig) == [("daemon.permitted_users[0]",
                                     f"no user {name!r} on this system")]


def test_shipped_configs_have_no_system_problems():
    for path in (MOTION_BED, PROTOTYPE):
        assert system_problems(load_rig(path)) == []
        assert permitted_ids(load_rig(path)) == (frozenset(), frozenset())


# ---------------------------------------------------------------------------------------------
# 3. Property: the payload mass

_BASE = motion_bed_data()

positive_masses = st.one_of(
    st.floats(min_value=0.0, exclude_min=True, allow_nan=False, allow_infinity=False),
    st.integers(min_value=1, max_value=10**12),
)
non_positive_masses = st.one_of(
    st.floats(max_value=0.0, allow_nan=False),  # includes -0.0 and -inf
    st.integers(min_value=-10**12, max_value=0),
)


@settings(max_examples=50, deadline=None)
@given(mass=positive_masses)
def test_any_positive_finite_mass_is_accepted(mass):
    data = copy.deepcopy(_BASE)
    data["payload"]["mass_kg"] = mass
    rig = parse_rig(data, "<property>")
    assert rig.payload.mass_kg == mass


@settings(max_examples=50, deadline=None)
@given(mass=non_positive_masses)
def test_any_non_positive_mass_is_rejected(mass):
    data = copy.deepcopy(_BASE)
    data["payload"]["mass_kg"] = mass
    with pytest.raises(ConfigError) as info:
        parse_rig(data, "<property>")
    assert "payload.mass_kg" in [k for k, _ in info.value.problems]
    assert "<property>" in str(info.value) and "payload.mass_kg" in str(info.value)
