"""``[host]``'s security settings (issue 19): the stewartd protocol needs a host key unless a
loopback rig says ``require_key = false`` (which ``host_warnings`` names), the key file is
refused when others can read it or it holds no key, and the Moog mode off loopback is warned
about."""

from __future__ import annotations

import pytest

from stewartd.errors import ConfigError
from stewartd.rig.config import host_warnings, read_host_key, read_rig_text
from stewartd.rig.loader import rig_from_text
from tests.conftest import RIG_FILES


def _rig(host: str):
    return rig_from_text(read_rig_text(RIG_FILES["prototype"]) + "\n[host]\n" + host, "test.toml")


def _problems(host: str) -> list[tuple[str, str]]:
    with pytest.raises(ConfigError) as err:
        _rig(host)
    return err.value.problems


def test_the_stewartd_protocol_needs_a_key_when_enabled():
    problems = _problems("enabled = true\n")
    assert [k for k, _ in problems] == ["host.key_file"]
    assert "require_key = false" in problems[0][1] and "openssl rand" in problems[0][1]
    _rig("enabled = false\n")  # off: nothing needed
    _rig('enabled = true\nprotocol = "moog"\n')  # the Moog mode has no key


def test_require_key_false_is_for_loopback_only_and_is_warned_about():
    problems = _problems('enabled = true\nrequire_key = false\nbind_address = "10.0.0.1"\n')
    assert [k for k, _ in problems] == ["host.require_key"] and "10.0.0.1" in problems[0][1]
    rig = _rig("enabled = true\nrequire_key = false\n")
    assert [k for k, _ in host_warnings(rig)] == ["host.require_key"]


def test_the_moog_mode_off_loopback_and_host_engage_are_warned_about():
    rig = _rig('enabled = true\nprotocol = "moog"\nbind_address = "10.1.2.3"\nallow = ["10.1.2.4"]\n'
               "allow_engage = true\n")
    keys = [k for k, _ in host_warnings(rig)]
    assert keys == ["host.protocol", "host.allow_engage"]
    assert "allow_ports is empty" in host_warnings(rig)[0][1]


def test_the_key_file(tmp_path):
    key = tmp_path / "host.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o640)
    rig = _rig(f'enabled = true\nkey_file = "{key}"\n')
    assert read_host_key(rig) == bytes([0xAB]) * 32
    key.chmod(0o644)
    with pytest.raises(ConfigError) as err:
        read_host_key(rig)
    assert err.value.problems[0][0] == "host.key_file" and "readable by others" in str(err.value)
    key.chmod(0o600)
    for text, words in (("not hex at all", "not hex"), ("abcd", "at least 16")):
        key.write_text(text)
        with pytest.raises(ConfigError) as err:
            read_host_key(rig)
        assert words in str(err.value), str(err.value)
    missing = _rig(f'enabled = true\nkey_file = "{tmp_path / "nope.key"}"\n')
    with pytest.raises(ConfigError) as err:
        read_host_key(missing)
    assert "No such file" in str(err.value)
