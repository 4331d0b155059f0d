"""The SIL scenario runner end to end: a real controller against the real plant in lockstep,
and the stewartctl commands as subprocesses."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from stewartd.control.trajectory import TrajectoryRefused
from stewartd.runtime.sim import run_scenario
from stewartd.studies.scenario import ScenarioError, load_scenario, parse_scenario
from tests.conftest import REPO_ROOT


@pytest.fixture(scope="module")
def pd_run(motion_bed):
    return run_scenario(motion_bed, load_scenario("paper-angular"), "pd", seed=0, duration_s=15.0)


def test_pd_tracks_the_paper_profile(pd_run, motion_bed):
    s = pd_run.summary
    assert s["controller"] == "pd" and s["scenario"] == "paper-angular"
    for axis in ("roll", "pitch", "yaw"):
        m = s[axis]
        assert len(m["amplitude_error"]) == 2 and len(m["phase_lag_deg"]) == 2
        # a flow-metering valve behind a position loop of about 1 Hz bandwidth: small error at
        # 0.2 Hz, more at 0.6 Hz, the response lagging at both
        assert 0 < m["amplitude_error"][0] < 0.15
        assert m["amplitude_error"][0] < m["amplitude_error"][1] < 0.5
        assert 0 < m["phase_lag_deg"][0] < m["phase_lag_deg"][1] < 60
        assert 0 < m["rms_error"] < 0.6  # deg
    for axis in ("surge", "sway", "heave"):
        assert axis not in s  # not excited
    # the stable baseline of the config: no limit cycle
    assert s["chattering_v_rms_above_20hz"] < 0.5
    assert s["saturated_fraction"] == 0.0
    assert s["min_cushion_margin_m"] > 0.3  # +/-1.5 deg moves each leg by about 35 mm only
    assert s["nonfinite_cycles"] == 0


def test_measured_pose_is_fk_of_quantised_lengths(pd_run, motion_bed):
    rec = pd_run.record
    step = motion_bed.legs.stroke_m / 20 * motion_bed.io.ad_step_v  # one LVDT AD step in m
    codes = (rec.y_m - motion_bed.legs.min_length_m) / step
    np.testing.assert_allclose(codes, np.round(codes), atol=1e-6)
    # the measured pose differs from the true one by about the quantisation, not more
    assert np.nanmax(np.abs(rec.pose_meas[:, 3:] - rec.pose_true[:, 3:])) < math.radians(0.05)


def test_the_paper_gains_limit_cycle(motion_bed):
    # Kv = 2e5 N s/m as printed: valves between their rails (the honest finding of issue 4)
    from stewartd.rig.loader import parse_rig

    data = motion_bed.model_dump()
    data["controller"]["kv_n_s_m"] = 2e5
    rig = parse_rig(data, "paper-gains")
    s = run_scenario(rig, load_scenario("paper-angular"), "pd", duration_s=10.0,
                     supervised=False).summary
    assert s["chattering_v_rms_above_20hz"] > 0.5
    assert s["saturated_fraction"] > 0.1
    # with the supervisor on, the limit cycle is a fault and the valves go to null
    s = run_scenario(rig, load_scenario("paper-angular"), "pd", duration_s=10.0).summary
    assert s["faults"] and s["final_state"] == "FAULT"
    assert s["faults"][0]["code"] in ("saturated", "leg_speed", "sensor_rate")


def test_refused_profile_moves_nothing(motion_bed):
    sc = parse_scenario({"duration_s": 10.0, "profile": {"heave": {
        "amplitudes_m": [0.5], "frequencies_hz": [0.2]}}}, "<test>", "too-far")
    with pytest.raises(TrajectoryRefused) as info:
        run_scenario(motion_bed, sc, "pd")
    assert "leg" in str(info.value) and info.value.time_s > 0


def test_scenario_for_another_rig_is_refused(prototype):
    with pytest.raises(ValueError, match="for rig 'motion-bed'"):
        run_scenario(prototype, load_scenario("paper-angular"), "pd")


def test_lvdt_break_shows_in_the_run(motion_bed):
    # The supervisor sees the railed channel, latches sensor_rail and stops with the valves at
    # null; the fault is reported as injected and as raised.
    sc = parse_scenario({"duration_s": 6.0, "profile": {"roll": {"amplitudes_deg": [0.5],
                                                                "frequencies_hz": [0.2]}},
                         "faults": [{"at_s": 5.5, "kind": "lvdt_break", "leg": 3}]}, "<test>", "break")
    res = run_scenario(motion_bed, sc, "pd", duration_s=6.0)
    assert res.summary["plant_faults"] == [{"kind": "lvdt_break", "at_s": 5.5, "leg": 3}]
    assert np.all(np.isfinite(res.record.valve_v))
    k = int(5.6 * motion_bed.loop.rate_hz)
    assert res.record.y_m[k, 2] == pytest.approx(motion_bed.legs.max_length_m, abs=1e-3)
    assert res.summary["faults"][0]["code"] == "sensor_rail"
    assert res.summary["final_state"] == "FAULT"
    assert np.all(res.record.valve_v[k:] == 0.0)


def run_ctl(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", *args], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_stewartctl_sim_json_and_plot(tmp_path):
    out, png = tmp_path / "run.json", tmp_path / "run.png"
    p = run_ctl("sim", "--config", "config/motion-bed.toml", "--controller", "pd", "--scenario",
                "paper-translational", "--duration", "10", "--json", str(out), "--plot", str(png))
    assert p.returncode == 0, p.stderr
    s = json.loads(out.read_text())
    for key in ("controller", "scenario", "faults", "timing", "min_cushion_margin_m",
                "chattering_v_rms_above_20hz", "saturated_fraction"):
        assert key in s
    for axis in ("surge", "sway", "heave"):
        assert set(s[axis]) >= {"amplitude_error", "phase_lag_deg", "rms_error", "peak_error"}
    assert s["timing"]["compute_p99_s"] > 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "surge" in p.stdout and "amplitude error" in p.stdout


def test_stewartctl_sim_refuses_bad_scenario_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('duration_s = 10\n[profile.roll]\namplitudes_deg = [1.0]\nfrequencies_hz = [0.2]\n'
                   '[plant]\nmass_scael = 2.0\n')
    p = run_ctl("sim", "--config", "config/motion-bed.toml", "--scenario", str(bad))
    assert p.returncode == 1
    assert "plant.mass_scael" in p.stderr and str(bad) in p.stderr


def test_stewartctl_design_exits_nonzero_when_an_assumption_fails():
    # Over the whole reachable workspace Assumption 2 fails on the motion bed (lambda_E ~ 2);
    # over the poses of the paper's angular profile it holds.
    whole = run_ctl("design", "config/motion-bed.toml", "--json")
    assert whole.returncode == 1
    d = json.loads(whole.stdout)["design"]
    assert d["lambda_E"] > 1 and d["assumption_2"] is False
    local = run_ctl("design", "config/motion-bed.toml", "--scenario", "paper-angular")
    assert local.returncode == 0, local.stderr
    assert "Assumption 2" in local.stdout and "holds" in local.stdout


def test_step_scenario_reaches_the_step_and_parks(motion_bed):
    # A 30 mm heave step (quintic, 1 s rise) beside a small roll sine: the platform follows the
    # step to within a few mm and the ramp-out brings it back to neutral.
    sc = parse_scenario({"duration_s": 11.0, "profile": {
        "heave": {"step_m": 0.03, "step_at_s": 1.0, "step_rise_s": 1.0},
        "roll": {"amplitudes_deg": [0.3], "frequencies_hz": [0.2]}}}, "<test>", "step")
    res = run_scenario(motion_bed, sc, "pd")
    rec = res.record
    k = int(9.0 * motion_bed.loop.rate_hz)
    assert rec.pose_cmd[k, 2] == pytest.approx(0.03, abs=1e-9)
    assert rec.pose_true[k, 2] == pytest.approx(0.03, abs=0.003)  # a P-like loop: small lag
    assert abs(rec.pose_true[-1, 2]) < 0.003  # parked by the ramp-out
    assert "roll" in res.summary and "heave" not in res.summary  # only sines get frequency metrics


def test_stewartctl_sim_reports_a_board_error_from_the_scenario(tmp_path):
    """The SIL board's link faults in a scenario's [[faults]]: the run reports board_io."""
    sc = tmp_path / "link.toml"
    sc.write_text('duration_s = 7.0\nrig = "motion-bed"\n[profile.roll]\namplitudes_deg = [0.5]\n'
                  'frequencies_hz = [0.2]\n[[faults]]\nat_s = 6.0\nkind = "board_timeout"\n'
                  'duration_s = 0.1\n')
    out = tmp_path / "run.json"
    p = run_ctl("sim", "--config", "config/motion-bed.toml", "--controller", "pd", "--scenario",
                str(sc), "--json", str(out))
    s = json.loads(out.read_text())
    assert s["faults"][0]["code"] == "board_io", (p.stdout, p.stderr)
    assert "no sample within" in s["faults"][0]["message"]
    assert s["plant_faults"][0]["kind"] == "board_timeout"
    assert s["final_state"] == "FAULT"


def test_a_board_fault_needs_its_duration():
    with pytest.raises(ScenarioError, match="duration_s"):
        parse_scenario({"duration_s": 6.0, "profile": {"roll": {"amplitudes_deg": [0.5],
                                                                "frequencies_hz": [0.2]}},
                        "faults": [{"at_s": 1.0, "kind": "board_read_error"}]}, "<test>", "x")
