"""``stewartctl config check`` run as a real subprocess (four runs: each takes 2-3 s because the
summary computes the M1 inertia bounds)."""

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
