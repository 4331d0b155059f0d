"""``stewartctl config check`` run as a real subprocess (a run that prints a summary takes 2-3 s
because the summary computes the M1 inertia bounds; a refused file returns at once)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
MOTION_BED = Path("config") / "motion-bed.toml"  # relative to REPO_ROOT, the cwd of each run


def stewartctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "stewartd.cli.stewartctl", *args],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=120,
    )


@pytest.fixture(scope="module")
def bad_file(tmp_path_factory) -> Path:
    """The motion bed with a negative payload mass."""
    text = (REPO_ROOT / MOTION_BED).read_text(encoding="utf-8")
    bad = text.replace("mass_kg = 2000.0", "mass_kg = -5.0")
    assert bad != text
    path = tmp_path_factory.mktemp("stewartctl") / "bad.toml"
    path.write_text(bad, encoding="utf-8")
    return path


def test_check_motion_bed_prints_summary():
    proc = stewartctl("config", "check", str(MOTION_BED))
    assert proc.returncode == 0, proc.stderr
    for needle in ("static load", "M1 bounds", "sigma_lo"):
        assert needle in proc.stdout, f"{needle!r} not in summary:\n{proc.stdout}"
    assert "motion-bed" in proc.stdout


def test_check_motion_bed_json():
    proc = stewartctl("config", "check", str(MOTION_BED), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["ok"] is True
    forces = out["summary"]["static_leg_force_n"]
    assert len(forces) == 6
    # 3985 N is a rounded hand value (2000 kg * g shared by six inclined legs): 2 %
    assert forces == [pytest.approx(3985.0, rel=0.02)] * 6


def test_check_bad_file_fails_naming_file_and_key(bad_file):
    proc = stewartctl("config", "check", str(bad_file))
    assert proc.returncode == 1
    assert str(bad_file) in proc.stderr
    assert "payload.mass_kg" in proc.stderr
    assert proc.stdout == ""


def test_check_bad_file_json(bad_file):
    proc = stewartctl("config", "check", str(bad_file), "--json")
    assert proc.returncode == 1
    out = json.loads(proc.stdout)
    assert out["ok"] is False
    assert out["file"] == str(bad_file)
    assert "payload.mass_kg" in [e["key"] for e in out["errors"]]
    assert all(e["reason"] for e in out["errors"])


def _write(tmp_path: Path, name: str, replace: tuple[str, str]) -> Path:
    text = (REPO_ROOT / MOTION_BED).read_text(encoding="utf-8")
    changed = text.replace(*replace)
    assert changed != text
    path = tmp_path / name
    path.write_text(changed, encoding="utf-8")
    return path


def _one_problem(proc: subprocess.CompletedProcess, path: Path) -> str:
    """The refusal of one file-level problem: exit 1, no traceback, nothing on stdout, the usual
    "N problem(s)" header and one line naming the file."""
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""
    header, line = proc.stderr.splitlines()
    assert header == f"{path}: 1 problem(s)"
    assert line.startswith(f"{path}: ")
    return line.removeprefix(f"{path}: ")


def test_check_not_utf8_file(tmp_path):
    path = tmp_path / "latin1.toml"
    text = (REPO_ROOT / MOTION_BED).read_text(encoding="utf-8")
    latin1 = text.replace('name = "motion-bed"', 'name = "motion-bed caf\u00e9"').encode("latin-1")
    assert b"\xe9" in latin1
    path.write_bytes(latin1)
    reason = _one_problem(stewartctl("config", "check", str(path)), path)
    assert reason.startswith("not UTF-8 text: byte 0xe9 at line ")
    assert "column" in reason and "offset" in reason


def test_check_not_utf8_file_json(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"a = 1\nb = 'caf\xe9'\n")
    proc = stewartctl("config", "check", str(path), "--json")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    out = json.loads(proc.stdout)
    assert out == {"ok": False, "file": str(path), "errors": [
        {"key": "", "reason": "not UTF-8 text: byte 0xe9 at line 2, column 9 (offset 14)"}]}


def test_stewartd_check_not_utf8_file(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"a = 1\nb = 'caf\xe9'\n")
    proc = subprocess.run(
        [sys.executable, "-m", "stewartd.cli.daemon", "--config", str(path), "--check"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr == f"{path}: not UTF-8 text: byte 0xe9 at line 2, column 9 (offset 14)\n"


def test_check_deep_nesting(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n", encoding="utf-8")
    reason = _one_problem(stewartctl("config", "check", str(path)), path)
    assert reason.startswith("nests too deeply")


def test_check_oversized_file(tmp_path):
    path = tmp_path / "huge.toml"
    with open(path, "wb") as fh:
        fh.truncate(2 << 30)  # sparse
    reason = _one_problem(stewartctl("config", "check", str(path)), path)
    assert reason.startswith(f"the file is 2 GiB ({2 << 30} bytes), above the 1 MiB")


NO_USER = "no-such-user-stewartd-test"
NO_GROUP = "no-such-group-stewartd-test"


@pytest.fixture(scope="module")
def unknown_ids_file(tmp_path_factory) -> Path:
    """The motion bed permitting root, an unknown user and an unknown group."""
    tmp = tmp_path_factory.mktemp("stewartctl-ids")
    path = _write(tmp, "ids.toml",
                  ("permitted_users = []", f'permitted_users = ["root", "{NO_USER}"]'))
    text = path.read_text(encoding="utf-8").replace("permitted_groups = []",
                                                    f'permitted_groups = ["{NO_GROUP}"]')
    path.write_text(text, encoding="utf-8")
    return path


def test_check_unknown_user_and_group(unknown_ids_file):
    path = unknown_ids_file
    proc = stewartctl("config", "check", str(path))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stdout == ""
    assert proc.stderr.splitlines() == [
        f"{path}: 2 problem(s)",
        f"{path}: daemon.permitted_users[1]: no user '{NO_USER}' on this system",
        f"{path}: daemon.permitted_groups[0]: no group '{NO_GROUP}' on this system",
    ]


def test_check_unknown_user_and_group_json(unknown_ids_file):
    proc = stewartctl("config", "check", str(unknown_ids_file), "--json")
    assert proc.returncode == 1
    out = json.loads(proc.stdout)
    assert out["ok"] is False and out["file"] == str(unknown_ids_file)
    assert out["errors"] == [
        {"key": "daemon.permitted_users[1]", "reason": f"no user '{NO_USER}' on this system"},
        {"key": "daemon.permitted_groups[0]", "reason": f"no group '{NO_GROUP}' on this system"},
    ]


def test_check_unknown_socket_group(tmp_path):
    path = _write(tmp_path, "group.toml",
                  ('# socket_group = "stewartd"', f'socket_group = "{NO_GROUP}"'))
    assert _one_problem(stewartctl("config", "check", str(path)), path) == (
        f"daemon.socket_group: no group '{NO_GROUP}' on this system")


def test_check_no_system_skips_the_lookups(unknown_ids_file):
    proc = stewartctl("config", "check", str(unknown_ids_file), "--no-system", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["ok"] is True


def test_check_help_documents_no_system():
    proc = stewartctl("config", "check", "--help")
    assert proc.returncode == 0
    assert "--no-system" in proc.stdout and "permitted_users" in proc.stdout
