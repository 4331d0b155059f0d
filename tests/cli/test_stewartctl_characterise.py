"""``stewartctl characterise``'s refusals: one line each, nothing run (the run itself is
tests/stewartd/studies/test_characterisation.py's and docs/benchmarks.md's quick runs')."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO_ROOT


def stewartctl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", *args], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=120)


def test_an_unknown_axis_is_named_with_the_ones_there_are(tmp_path):
    p = stewartctl("characterise", "--config", "config/motion-bed.toml", "--axes", "heave,bob",
                   "--report", str(tmp_path / "r"))
    assert p.returncode == 2
    assert p.stderr.strip() == ("stewartctl characterise: --axes bob: expected some of surge, "
                                "sway, heave, roll, pitch, yaw")
    assert not (tmp_path / "r").exists()


def test_a_bad_rig_file_is_the_config_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((REPO_ROOT / "config/motion-bed.toml").read_text().replace(
        "mass_kg = ", "mass_kg = -", 1))
    p = stewartctl("characterise", "--config", str(bad), "--quick", "--report", str(tmp_path / "r"))
    assert p.returncode == 1
    assert "bad.toml" in p.stderr and "mass_kg" in p.stderr and "Traceback" not in p.stderr
