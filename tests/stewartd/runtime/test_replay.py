"""``stewartctl replay``: a host log through the dispatcher, the supervisor and the SIL plant
offline. Logs that follow cleanly, one the supervisor refuses (a jump), and the refusals of
malformed files, each naming the line and column."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from stewartd.rig.kinematics import solver_of
from stewartd.runtime.replay import ReplayError, read_log, replay
from tests.conftest import REPO_ROOT

POSE_HEADER = "time_s,surge_m,sway_m,heave_m,roll_deg,pitch_deg,yaw_deg"


def _write(path, header, rows):
    path.write_text(header + "\n" + "\n".join(",".join(f"{v:.6g}" for v in r) for r in rows) + "\n")
    return path


def _roll(tmp_path, amp_deg=1.0, jump_at_s=None):
    t = np.arange(0, 3.0, 1 / 60)
    roll = amp_deg * np.sin(2 * np.pi * 0.5 * t)
    if jump_at_s is not None:
        roll = np.where(t > jump_at_s, 3.0, 0.0)
    return _write(tmp_path / "roll.csv", POSE_HEADER, [(x, 0, 0, 0, r, 0, 0) for x, r in zip(t, roll)])


def test_a_stream_the_rig_can_follow_is_clean(motion_bed, tmp_path):
    log = read_log(_roll(tmp_path))
    assert log.mode == "pose" and len(log.t_s) == 180
    r = replay(motion_bed, log)
    assert r.clean and r.accepted == 180 and r.refused == 0 and r.final_state == "ENGAGED"
    # the platform followed: a 1 deg roll at 0.5 Hz moves the legs at a few cm/s (J at
    # neutral times 2 pi f amp), far inside the 0.15 m/s of the workspace
    J = solver_of(motion_bed).jacobian(np.zeros(6))
    expected = float(np.abs(J[:, 3]).max()) * 2 * math.pi * 0.5 * math.radians(1.0)
    assert 0.5 * expected < r.peak_leg_speed_m_s < 2.0 * expected
    assert r.saturated_fraction == 0.0 and r.min_cushion_margin_m > 0.3


def test_cueing_samples_go_through_the_washout(motion_bed, tmp_path):
    t = np.arange(0, 3.0, 1 / 60)
    path = _write(tmp_path / "cue.csv", "time_s,fx_m_s2,fy_m_s2,fz_m_s2,p_rad_s,q_rad_s,r_rad_s",
                  [(x, 1.0 if x > 0.5 else 0.0, 0, -9.80665, 0, 0, 0) for x in t])
    r = replay(motion_bed, read_log(path))
    assert r.mode == "cueing" and r.clean and r.accepted == len(t)
    assert r.peak_leg_speed_m_s > 1e-3  # the cue moved the platform (surge and the tilt)


def test_a_jump_is_refused_and_the_platform_holds_where_it_was(motion_bed, tmp_path):
    r = replay(motion_bed, read_log(_roll(tmp_path, jump_at_s=1.0)))
    assert not r.clean and r.refused > 100 and r.accepted == 61  # up to 1.0 s, 60 Hz
    assert "at once" in r.refusals[0]["reason"] and r.refusals[0]["time_s"] > 1.0
    # every sample after the jump refused, but the host is there (a refusal is not silence):
    # no host timeout while it streams, the platform holds at neutral, nothing moved it
    assert r.faults == [] and r.final_state == "ENGAGED"
    assert r.peak_leg_speed_m_s < 0.01


@pytest.mark.parametrize("text, words", [
    ("", "empty"),
    ("time_s,a,b,c,d,e,f\n0,1,2,3,4,5,6\n", "line 1: header"),
    (POSE_HEADER + "\n0,0,0,0,0,0,0\n0.1,0,0,x,0,0,0\n", "line 3, column heave_m: 'x' is not a number"),
    (POSE_HEADER + "\n0,0,0,0,0,0,0\n0.1,0,0,0,0,0\n", "line 3: 6 values, expected 7"),
    (POSE_HEADER + "\n0.2,0,0,0,0,0,0\n0.1,0,0,0,0,0,0\n", "line 3, column time_s: 0.1 s does not follow 0.2 s"),
    (POSE_HEADER + "\n0,0,0,nan,0,0,0\n", "line 2, column heave_m: nan is not finite"),
    (POSE_HEADER + "\n", "no samples"),
])
def test_a_malformed_log_is_refused_naming_where(tmp_path, text, words):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ReplayError, match="bad.csv") as err:
        read_log(path)
    assert words in str(err.value)


def test_the_command_reports_and_exits_3_when_not_clean(tmp_path):
    path = _roll(tmp_path, jump_at_s=1.0)
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "replay", "--config",
                        "config/motion-bed.toml", "--input", str(path), "--json", str(tmp_path / "r.json")],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 3, p.stderr
    assert "refused at" in p.stdout and "NOT clean" in p.stdout
    assert (tmp_path / "r.json").exists()
    bad = tmp_path / "bad.csv"
    bad.write_text("nonsense\n")
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "replay", "--config",
                        "config/motion-bed.toml", "--input", str(bad)],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and p.stderr.startswith("stewartctl replay: ") and "Traceback" not in p.stderr
