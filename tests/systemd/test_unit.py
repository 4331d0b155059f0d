"""The systemd unit: systemd's own verifier accepts it, and it says what the daemon needs.

No systemd runs as PID 1 where these tests run, so the unit is never started here; what can be
checked is that systemd parses every line of it (``systemd-analyze verify``) and that the
settings the control loop depends on are present and the ones that would break it are absent.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
UNIT = REPO_ROOT / "systemd" / "stewartd.service"
INSTALLED_BINARY = "/usr/local/bin/stewartd"
EXEC_START = (f"ExecStart={INSTALLED_BINARY} --config /etc/stewartd/rig.toml "
              "--backend ${STEWARTD_BACKEND}")

# How systemd reports a line it did not take: "<file>:<line>: Unknown key ...", "... Invalid ...",
# "Failed to parse ..., ignoring". Any of these about the unit means a setting is silently not in
# force. (Used to recognise the complaints in the broken copy; the good unit may have no line at
# all about it.)
COMPLAINTS = re.compile(r"unknown (key|section|lvalue)|invalid|failed to parse|ignoring|"
                        r"not supported|deprecated|unsupported", re.IGNORECASE)

TRUE = {"1", "yes", "y", "true", "t", "on"}


# -- a small unit-file parser ------------------------------------------------------------------

def parse_unit(text: str) -> dict[str, list[tuple[str, str]]]:
    """Sections to their (key, value) assignments in file order, repeated keys kept.

    systemd's syntax, as far as this unit needs it: ``[Section]`` headers, ``#`` and ``;``
    comment lines, ``KEY=VALUE`` with whitespace around ``=`` ignored, and a trailing backslash
    continuing the value on the next line. A key may repeat (``DeviceAllow=``); for list-valued
    keys an empty assignment resets the list, which :func:`values` applies.
    """
    sections: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] | None = None
    pending = ""
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if pending:
            line = pending + " " + line
            pending = ""
        if not line or line[0] in "#;":
            continue
        if line.endswith("\\"):
            pending = line[:-1].rstrip()
            continue
        if line.startswith("["):
            assert line.endswith("]"), f"line {number}: malformed section header {raw!r}"
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None, f"line {number}: assignment before any section: {raw!r}"
        assert "=" in line, f"line {number}: not KEY=VALUE: {raw!r}"
        key, value = line.split("=", 1)
        current.append((key.strip(), value.strip()))
    assert not pending, "the file ends inside a continued line"
    return sections


def values(section: list[tuple[str, str]], key: str) -> list[str]:
    """Every value assigned to ``key``, after systemd's "empty assignment resets" rule."""
    out: list[str] = []
    for k, v in section:
        if k == key:
            out = [] if v == "" else out + [v]
    return out


def last(section: list[tuple[str, str]], key: str) -> str | None:
    """The value in force for a single-valued key (the last assignment wins), or None."""
    found = values(section, key)
    return found[-1] if found else None


def seconds(span: str) -> float:
    """A systemd time span ("30s", "2min 30s", "500ms", a bare number = seconds) in seconds."""
    units = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0}
    total = 0.0
    parts = re.findall(r"([0-9.]+)\s*([a-z]*)", span)
    assert parts and "".join(n + u for n, u in parts) == span.replace(" ", ""), span
    for number, unit in parts:
        total += float(number) * units[unit or "s"]
    return total


@pytest.fixture(scope="module")
def unit() -> dict[str, list[tuple[str, str]]]:
    return parse_unit(UNIT.read_text())


@pytest.fixture(scope="module")
def service(unit) -> list[tuple[str, str]]:
    return unit["Service"]


# -- systemd-analyze verify --------------------------------------------------------------------

def _systemd_analyze() -> str:
    path = shutil.which("systemd-analyze") or (
        "/usr/bin/systemd-analyze" if Path("/usr/bin/systemd-analyze").exists() else None)
    if path is None:
        pytest.skip("systemd-analyze is not installed (Debian: apt-get install systemd); "
                    "the unit cannot be verified on this machine")
    return path


def _test_binary() -> Path:
    """An executable that exists here, to stand in for /usr/local/bin/stewartd."""
    candidate = Path(sys.executable).parent / "stewartd"
    if not candidate.is_file():
        found = shutil.which("stewartd")
        assert found, ("the stewartd console script is not installed in this environment; "
                       "install the project (./tools/test does) before running this test")
        candidate = Path(found)
    return candidate.resolve()


def _copy_with_exec_start(tmp_path: Path, binary: Path, text: str | None = None) -> Path:
    """The unit as ``stewartd.service`` in tmp_path, with only the ExecStart binary replaced."""
    original = UNIT.read_text() if text is None else text
    assert original.count(EXEC_START) == 1, "the unit's ExecStart= line is not the expected one"
    copy = original.replace(f"ExecStart={INSTALLED_BINARY} ", f"ExecStart={binary} ", 1)
    changed = [(a, b) for a, b in zip(original.splitlines(), copy.splitlines()) if a != b]
    assert len(changed) == 1 and changed[0][0] == EXEC_START, changed
    path = tmp_path / "stewartd.service"
    path.write_text(copy)
    return path


def _verify(analyze: str, path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [analyze, "verify", "--man=no", "--recursive-errors=no", str(path)],
        capture_output=True, text=True, timeout=120,
        env={"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "LANG": "C.UTF-8",
             "SYSTEMD_LOG_COLOR": "0"})


def _lines_about(stderr: str, path: Path) -> list[str]:
    return [line for line in stderr.splitlines() if str(path) in line or "stewartd.service" in line]


def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    """``systemd-analyze verify`` passes on the unit, and says nothing about any of its lines.

    What is verified is a copy of the unit in tmp_path in which ONLY the ``ExecStart=`` binary,
    ``/usr/local/bin/stewartd`` (the rig PC's link, absent on a developer PC and in CI), is
    replaced by the test environment's own ``stewartd`` console script; every other byte is the
    unit's. verify refuses a unit whose ExecStart binary is missing or not executable, so without
    the replacement it would fail on a fact about this machine, not about the unit.

    ``User=stewartd`` needs no such help: verify does not resolve users or groups (that happens
    when the service starts), so a machine without the stewartd user verifies the unit as is.

    verify exits 0 even for an unknown key or an unparsable value (it prints "Unknown key ...,
    ignoring" and goes on), so the exit status alone proves little: every stderr line that names
    the unit (its path or ``stewartd.service``) fails the test, whatever it says; lines about the
    machine's other unit files are not the unit's business and pass. ``--recursive-errors=no``
    keeps the exit status about this unit, not about the machine's other unit files
    (multi-user.target and the like); ``--man=no`` skips the man-page lookup.
    """
    analyze = _systemd_analyze()
    copy = _copy_with_exec_start(tmp_path, _test_binary())
    result = _verify(analyze, copy)
    about_unit = _lines_about(result.stderr, copy)
    assert result.returncode == 0, result.stderr
    assert about_unit == [], "\n".join(about_unit)


def test_systemd_analyze_verify_does_report_bad_lines(tmp_path):
    """The check above can fail: verify does print the complaints it is reading stderr for.

    A copy of the unit with one unknown key and two unparsable values (and the same ExecStart
    replacement) must produce a complaint naming each of the three lines. If a systemd version
    stopped reporting them, or reported them in another form, the test above would pass for a
    broken unit; this one fails instead.
    """
    analyze = _systemd_analyze()
    broken = UNIT.read_text().replace(
        "WatchdogSec=2s\n",
        "WatchdogSec=2s\nWatchdogSecs=2s\nLimitRTPRIO=banana\nRestrictAddressFamilies=AF_BOGUS\n", 1)
    copy = _copy_with_exec_start(tmp_path, _test_binary(), broken)
    bad_lines = [n for n, line in enumerate(broken.splitlines(), start=1)
                 if line in ("WatchdogSecs=2s", "LimitRTPRIO=banana", "RestrictAddressFamilies=AF_BOGUS")]
    assert len(bad_lines) == 3
    result = _verify(analyze, copy)
    reported = _lines_about(result.stderr, copy)
    for n in bad_lines:
        assert any(f"{copy}:{n}:" in line and COMPLAINTS.search(line) for line in reported), (
            f"verify said nothing about line {n}:\n{result.stderr}")


def test_verify_needs_the_exec_start_replacement(tmp_path):
    """Why the copy is needed: where /usr/local/bin/stewartd is missing, verify fails on it."""
    analyze = _systemd_analyze()
    if Path(INSTALLED_BINARY).exists():
        pytest.skip(f"{INSTALLED_BINARY} exists on this machine (a rig PC)")
    path = tmp_path / "stewartd.service"
    path.write_text(UNIT.read_text())
    result = _verify(analyze, path)
    assert result.returncode != 0
    assert INSTALLED_BINARY in result.stderr


# -- the settings the daemon depends on --------------------------------------------------------

def test_the_parser_reads_repeated_keys_resets_and_continuations():
    parsed = parse_unit("# c\n[Service]\n; c\nA=1\nA=2\nB = x \\\n  y\nA=\nA=3\n[Install]\nW=t\n")
    assert values(parsed["Service"], "A") == ["3"]
    assert last(parsed["Service"], "B") == "x y"
    assert parsed["Install"] == [("W", "t")]
    assert seconds("2s") == 2 and seconds("1min 30s") == 90 and seconds("500ms") == 0.5


def test_sections(unit):
    assert list(unit) == ["Unit", "Service", "Install"]
    assert values(unit["Install"], "WantedBy") == ["multi-user.target"]


def test_readiness_and_watchdog(service):
    assert last(service, "Type") == "notify"
    assert last(service, "NotifyAccess") == "main"
    watchdog = last(service, "WatchdogSec")
    assert watchdog is not None and 0 < seconds(watchdog) <= 10


def test_restart_policy_and_start_limit(unit, service):
    assert last(service, "Restart") == "on-failure"
    assert 1 <= seconds(last(service, "RestartSec")) <= 60
    assert seconds(last(unit["Unit"], "StartLimitIntervalSec")) > 0
    assert int(last(unit["Unit"], "StartLimitBurst")) >= 1


def test_stop_gives_time_to_park(service):
    assert last(service, "KillSignal") == "SIGTERM"
    assert seconds(last(service, "TimeoutStopSec")) >= 30


def test_exec_start_and_backend_environment(service):
    assert values(service, "ExecStart") == [EXEC_START.split("=", 1)[1]]
    assert "STEWARTD_BACKEND=sil" in values(service, "Environment")
    assert values(service, "EnvironmentFile") == ["-/etc/stewartd/stewartd.env"]


def test_user_group_and_directories(service):
    assert last(service, "User") == "stewartd"
    assert last(service, "Group") == "stewartd"
    assert last(service, "DynamicUser") is None
    assert "dialout" in " ".join(values(service, "SupplementaryGroups")).split()
    assert last(service, "RuntimeDirectory") == "stewartd"
    assert last(service, "RuntimeDirectoryMode") == "0750"
    assert last(service, "StateDirectory") == "stewartd"
    assert "/var/lib/stewartd" in " ".join(values(service, "ReadWritePaths")).split()


def test_realtime_limits_and_capabilities(service):
    assert last(service, "LimitRTPRIO") == "90"
    assert last(service, "LimitMEMLOCK") == "infinity"
    for key in ("CapabilityBoundingSet", "AmbientCapabilities"):
        assert set(" ".join(values(service, key)).split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}, key
    assert last(service, "CPUAffinity") is None      # documented, left commented


def test_devices_stay_reachable(service):
    assert last(service, "DevicePolicy") == "closed"
    allowed = {tuple(v.split()) for v in values(service, "DeviceAllow")}
    assert ("char-ttyUSB", "rw") in allowed
    assert ("char-ttyACM", "rw") in allowed


def test_address_families_allow_can(service):
    families = " ".join(values(service, "RestrictAddressFamilies"))
    assert not families.startswith("~"), "an allow list, not a deny list"
    assert {"AF_UNIX", "AF_CAN", "AF_NETLINK"} <= set(families.split())


def test_hardening_that_keeps_the_loop(service):
    expected = {"ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
                "NoNewPrivileges": "yes", "ProtectKernelTunables": "yes",
                "ProtectKernelModules": "yes", "ProtectControlGroups": "yes",
                "LockPersonality": "yes", "SystemCallArchitectures": "native"}
    assert {key: last(service, key) for key in expected} == expected


@pytest.mark.parametrize("key, why", [
    ("RestrictRealtime", "refuses SCHED_FIFO, the control loop itself"),
    ("PrivateDevices", "hides the serial DAQ adapters (/dev/ttyUSB*, /dev/ttyACM*)"),
    ("PrivateNetwork", "hides the CAN interfaces"),
    ("MemoryDenyWriteExecute", "refuses numba's JIT-compiled code"),
    ("PrivateUsers", "capabilities in a user namespace do not allow SCHED_FIFO on the host"),
])
def test_settings_that_would_break_the_loop_are_off(service, key, why):
    value = last(service, key)
    assert value is None or value.lower() not in TRUE, f"{key}={value}: {why}"
