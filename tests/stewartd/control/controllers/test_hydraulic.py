"""The hydraulic-aware law (stewartd.control.controllers.hydraulic) against hand calculations:
the flow feedforward's inverse of the square-root law (a known flow gives the known volts; the
steady chamber pressures it implies carry the measured load), load-pressure compensation, the
sign at the flow reversal, each ablation switch removing its own term, missing and non-finite
pressures, the stream's derivatives, and a short lockstep SIL run against PD.

The algebraic tests use the cheap neutral-pose design of test_controllers.py and put the law-2
error at zero (y = y_d, y_dot = y_dot_d), where law 2's force is exactly zero, so each added term
is seen alone.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from stewartd.control.controllers.hydraulic import HydraulicAwareController
from stewartd.control.design import compute_design
from stewartd.errors import ConfigError
from stewartd.rig.loader import parse_rig

ROOT = Path(__file__).resolve().parents[4]
MOTION_BED = ROOT / "config" / "motion-bed.toml"

NO_CHAMBERS = [f"lvdt{i}" for i in range(1, 7)] + ["supply", "return"]
# every added part off: a test switches on what it looks at
ALL_OFF = {"flow_feedforward": False, "load_pressure_compensation": False,
           "valve_lag_compensation": False, "pressure_feedback": False,
           "friction_compensation": False, "stream_derivatives": False}
# the volts go through force = fs * V and back V = force / fs: a few ulps
RTOL = 1e-12


def rig_with(hydraulic: dict | None = None, channels: list[str] | None = None):
    data = tomllib.loads(MOTION_BED.read_text())
    table = data["controller"].setdefault("hydraulic", {})
    table.update(hydraulic or {})
    if channels is not None:
        data["io"]["ad_channels"] = channels
        data["io"]["pressure_channels"] = None
    return parse_rig(data, "test")


@pytest.fixture(scope="module")
def design(motion_bed):
    return compute_design(motion_bed, poses=np.zeros((1, 6)), v_max=0.1, a_max=0.5, samples=5,
                          velocity_samples=20)


def pressures(pa, pb, ps=105e5, pt=3e5):
    buf = np.full(14, np.nan)
    buf[0:12:2], buf[1:12:2], buf[12], buf[13] = pa, pb, ps, pt
    return buf


def step(ctl, v, a=0.0, y=None):
    """One cycle with zero law-2 error, desired velocity v and acceleration a on every leg."""
    y = np.full(6, 1.5) if y is None else y
    vd = np.full(6, float(v)) if np.isscalar(v) else np.asarray(v, float)
    ad = np.full(6, float(a))
    return ctl.update(y, vd, y, vd, ad).copy()


def ff_only(design, **extra):
    ctl = HydraulicAwareController(rig_with({**ALL_OFF, "flow_feedforward": True, **extra}), design)
    return ctl


# ---------------------------------------------------------------------------------------------
# Flow feedforward: the inverse of the square-root law


def test_feedforward_hand_number_extending(design):
    """v = 0.05 m/s, p_L = 9 bar (p_A = 9 bar + alpha 0 bar), p_S = 110 bar, p_T = 3 bar.
    alpha = 2.942/4.418 = 0.66591, 1 + alpha^3 = 1.29530; drop = (110 - 0.66591*3 - 9) bar /
    1.29530 = 76.432 bar, sqrt = 2764.6 Pa^0.5; k_v = 5e-4 / sqrt(35e5) = 2.67261e-7;
    u = 4.418e-3 * 0.05 / (2.67261e-7 * 2764.6) = 0.29897, less the underlap 0.005 (the land is
    open that much at null): 0.29397, 2.9397 V (five figures by hand)."""
    ctl = ff_only(design, load_pressure_compensation=True)
    ctl.bind_pressures(pressures(9e5, 0.0, ps=110e5, pt=3e5))
    volts = step(ctl, 0.05)
    np.testing.assert_allclose(volts, 2.9397, rtol=2e-4)


@pytest.mark.parametrize("v", [0.002, 0.05, 0.14])
@pytest.mark.parametrize("pa, pb", [(60e5, 40e5), (30e5, 75e5), (80e5, 10e5)])
def test_feedforward_flows_carry_the_measured_load_extending(design, v, pa, pb):
    """The volts' spool opening u, put back into the valve's two metering lands at steady motion
    (P->A carries A_A v, B->T carries A_B v), gives chamber pressures whose load pressure is the
    measured p_A - alpha p_B: the inverse is exact (1e-9: the square roots' rounding). A flow
    beyond the valve's full opening (0.14 m/s against 73 bar of load) is the inverse's value
    clipped at the rail, and the cycle counts as saturated."""
    ps, pt = 105e5, 3e5
    ctl = ff_only(design, load_pressure_compensation=True)
    ctl.bind_pressures(pressures(pa, pb, ps, pt))
    volts = step(ctl, v)
    u = ctl.force_n / ctl.force_scale_n_per_v / 10.0  # before clipping: the inverse itself
    beyond = np.abs(u) > 1.0  # a flow the valve cannot pass: the DA's rail, counted
    assert ctl.saturated == bool(beyond.any())
    np.testing.assert_allclose(volts, np.clip(10.0 * u, -10.0, 10.0), rtol=RTOL)
    hy = ctl.rig.hydraulics
    kv, aa, ab = hy.valve_flow_coefficient_m3_s_pa05, hy.piston_area_m2, hy.annulus_area_m2
    assert np.all(u > 0)
    u = u + np.sign(u) * hy.valve_underlap_fraction  # the land's opening: command + underlap
    pa_ss = ps - (aa * v / (kv * u)) ** 2
    pb_ss = pt + (ab * v / (kv * u)) ** 2
    np.testing.assert_allclose(pa_ss - ab / aa * pb_ss, pa - ab / aa * pb, rtol=0, atol=1e-9 * ps)


@pytest.mark.parametrize("v", [-0.002, -0.05, -0.14])
@pytest.mark.parametrize("pa, pb", [(60e5, 40e5), (30e5, 75e5)])
def test_feedforward_flows_carry_the_measured_load_retracting(design, v, pa, pb):
    """Retracting: P->B carries A_B |v|, A->T carries A_A |v|."""
    ps, pt = 105e5, 3e5
    ctl = ff_only(design, load_pressure_compensation=True)
    ctl.bind_pressures(pressures(pa, pb, ps, pt))
    volts = step(ctl, v)
    u = ctl.force_n / ctl.force_scale_n_per_v / 10.0  # before clipping: the inverse itself
    beyond = np.abs(u) > 1.0  # a flow the valve cannot pass: the DA's rail, counted
    assert ctl.saturated == bool(beyond.any())
    np.testing.assert_allclose(volts, np.clip(10.0 * u, -10.0, 10.0), rtol=RTOL)
    hy = ctl.rig.hydraulics
    kv, aa, ab = hy.valve_flow_coefficient_m3_s_pa05, hy.piston_area_m2, hy.annulus_area_m2
    assert np.all(u < 0)
    u = u + np.sign(u) * hy.valve_underlap_fraction  # the land's opening: command + underlap
    pa_ss = pt + (aa * v / (kv * u)) ** 2
    pb_ss = ps - (ab * v / (kv * u)) ** 2
    np.testing.assert_allclose(pa_ss - ab / aa * pb_ss, pa - ab / aa * pb, rtol=0, atol=1e-9 * ps)


def test_feedforward_sign_and_zero_at_the_flow_reversal(design):
    """u is zero at v = 0 and takes v's sign; on each side it is linear in v with the slope of
    that side's land drop (inside twice the underlap, half of it: both lands open): the
    slopes' ratio is sqrt(drop_ret / drop_ext) (1e-9: rounding)."""
    ctl = ff_only(design, load_pressure_compensation=True)
    pa, pb, ps, pt = 50e5, 45e5, 105e5, 3e5
    ctl.bind_pressures(pressures(pa, pb, ps, pt))
    assert np.all(step(ctl, 0.0) == 0.0)
    up, down = step(ctl, 1e-6), step(ctl, -1e-6)
    assert np.all(up > 0) and np.all(down < 0)
    a = 2.942e-3 / 4.418e-3
    pl = pa - a * pb
    d_ext, d_ret = ps - a * pt - pl, a * ps - pt + pl  # both over (1 + a^3): it cancels
    np.testing.assert_allclose(up / -down, math.sqrt(d_ret / d_ext), rtol=1e-9)


def test_load_pressure_compensation_direction_and_switch(design):
    """A larger load pressure needs more volts to extend (less drop across P->A) and fewer to
    retract; switched off, the measured pressures change nothing (p_L = 0, rated supply)."""
    on = ff_only(design, load_pressure_compensation=True)
    low, high = pressures(20e5, 20e5), pressures(70e5, 20e5)
    on.bind_pressures(low)
    ext_low, ret_low = step(on, 0.05), step(on, -0.05)
    on.bind_pressures(high)
    ext_high, ret_high = step(on, 0.05), step(on, -0.05)
    assert np.all(ext_high > ext_low) and np.all(np.abs(ret_high) < np.abs(ret_low))
    off = ff_only(design, load_pressure_compensation=False)
    off.bind_pressures(low)
    a = step(off, 0.05)
    off.bind_pressures(high)
    np.testing.assert_array_equal(step(off, 0.05), a)
    hy = off.rig.hydraulics
    al = hy.annulus_area_m2 / hy.piston_area_m2
    drop = (hy.supply_pa - al * hy.tank_pa) / (1 + al**3)
    hand = 10.0 * (hy.piston_area_m2 * 0.05 / (hy.valve_flow_coefficient_m3_s_pa05 * math.sqrt(drop))
                   - hy.valve_underlap_fraction)
    np.testing.assert_allclose(a, hand, rtol=RTOL)


def test_measured_supply_sag_asks_for_more_volts(design):
    ctl = ff_only(design, load_pressure_compensation=True)
    ctl.bind_pressures(pressures(40e5, 30e5, ps=110e5))
    full = step(ctl, 0.05)
    ctl.bind_pressures(pressures(40e5, 30e5, ps=80e5))
    assert np.all(step(ctl, 0.05) > 1.1 * full)


# ---------------------------------------------------------------------------------------------
# Each ablation switch removes its own term


def test_valve_lag_lead_is_the_time_constant_plus_half_a_period(design):
    ctl = ff_only(design, valve_lag_compensation=True)
    lag = ff_only(design)
    hy = ctl.rig.hydraulics
    assert ctl.lead_s == pytest.approx(hy.valve_time_constant_s + 0.5e-3, rel=1e-15)
    # with the lead, the feedforward at (v, a) is the one without it at v + lead a
    np.testing.assert_allclose(step(ctl, 0.04, a=2.0), step(lag, 0.04 + ctl.lead_s * 2.0),
                               rtol=RTOL)
    assert not np.allclose(step(lag, 0.04, a=2.0), step(lag, 0.04 + ctl.lead_s * 2.0))


def friction_n(hy, v, eps=0.002):
    return ((hy.friction_coulomb_n + (hy.friction_static_n - hy.friction_coulomb_n)
             * math.exp(-(v / hy.friction_stribeck_speed_m_s) ** 2)) * math.tanh(v / eps)
            + hy.friction_viscous_n_s_m * v)


def test_friction_compensation_swaps_the_measured_speeds_friction_for_the_desired(design):
    """With transducers the measured load pressure holds the friction of the measured speed:
    the feedforward's load is that plus (F_f(v_d) - F_f(y_dot)) / A_A, i.e. exactly the
    feedforward without compensation given chamber A that much higher; at y_dot = v_d nothing
    changes; off, nothing; without transducers it is F_f(v_d) / A_A on the nominal load."""
    base = {"load_pressure_compensation": True, "friction_smoothing_m_s": 0.002}
    on = ff_only(design, friction_compensation=True, **base)
    off = ff_only(design, **base)
    hy = on.rig.hydraulics
    y, zero = np.full(6, 1.5), np.zeros(6)
    for v_d, v_m in ((0.02, 0.0), (0.001, -0.004), (-0.05, -0.03), (0.0, 0.003)):
        on.bind_pressures(pressures(50e5, 45e5))
        vd, vm = np.full(6, v_d), np.full(6, v_m)
        got = on.update(y, vm, y, vd, zero).copy()
        shift = (friction_n(hy, v_d) - friction_n(hy, v_m)) / hy.piston_area_m2
        np.testing.assert_allclose(on.friction_load_pa, shift, rtol=1e-12, atol=1e-9)
        off.bind_pressures(pressures(50e5 + shift, 45e5))
        np.testing.assert_allclose(got, off.update(y, vm, y, vd, zero), rtol=1e-12, atol=1e-12)
    on.bind_pressures(pressures(50e5, 45e5))
    off.bind_pressures(pressures(50e5, 45e5))
    np.testing.assert_allclose(step(on, 0.03), step(off, 0.03), rtol=RTOL)  # y_dot = v_d
    assert np.all(off.friction_load_pa == 0.0)
    rig = rig_with({**ALL_OFF, "flow_feedforward": True, "friction_compensation": True, **base},
                   channels=NO_CHAMBERS)
    blind = HydraulicAwareController(rig, design)
    step(blind, 0.004)
    np.testing.assert_allclose(blind.friction_load_pa, friction_n(hy, 0.004) / hy.piston_area_m2,
                               rtol=1e-12)
    assert np.all(step(blind, 0.0) == 0.0)  # smooth through zero: nothing at rest


def test_underlap_is_taken_out_of_the_feedforward(design):
    """Outside twice the underlap d the command is the needed opening less d (the plant's land
    is open d at null); inside it half the needed opening (both lands pass flow)."""
    ctl = ff_only(design)  # no load compensation: the rated drop, a fixed gain
    hy = ctl.rig.hydraulics
    al = hy.annulus_area_m2 / hy.piston_area_m2
    d = hy.valve_underlap_fraction
    for v in (0.05, 0.0005, -0.0005, -0.05):
        drop = ((hy.supply_pa - al * hy.tank_pa) if v > 0 else (al * hy.supply_pa - hy.tank_pa)
                ) / (1 + al**3)  # p_L = 0: extending, retracting
        need = hy.piston_area_m2 * v / (hy.valve_flow_coefficient_m3_s_pa05 * math.sqrt(drop))
        hand = need - d * math.copysign(1.0, need) if abs(need) >= 2 * d else need / 2
        np.testing.assert_allclose(step(ctl, v), 10.0 * hand, rtol=1e-12)


def test_pressure_feedback_is_a_high_pass_of_the_leg_force(design):
    """A step of the measured leg force dF gives -k dF / A_A / 1e5 volts (k per bar of load
    pressure) at once, decaying by the high-pass's factor a = 1 / (1 + 2 pi f dt) a cycle; off,
    nothing; a constant force gives nothing."""
    k, f_hp = 0.3, 2.0
    ctl = HydraulicAwareController(rig_with({**ALL_OFF, "pressure_feedback": True,
                                             "pressure_feedback_v_per_bar": k,
                                             "pressure_highpass_hz": f_hp}), design)
    hy = ctl.rig.hydraulics
    buf = pressures(40e5, 40e5)
    ctl.bind_pressures(buf)
    assert np.all(step(ctl, 0.0) == 0.0)  # first cycle primes the filter
    assert np.all(step(ctl, 0.0) == 0.0)  # constant force: nothing
    buf[0:12:2] += 1e5  # chamber A up one bar: dF = A_A * 1e5, p_L up one bar
    a = 1.0 / (1.0 + 2 * math.pi * f_hp * 1e-3)
    first = step(ctl, 0.0)
    np.testing.assert_allclose(first, -k * a, rtol=1e-12)
    np.testing.assert_allclose(step(ctl, 0.0), -k * a * a, rtol=1e-12)
    buf[1:12:2] += 1e5 * hy.piston_area_m2 / hy.annulus_area_m2  # B up: leg force back
    back = step(ctl, 0.0)
    np.testing.assert_allclose(back, -k * a * (a * a - 1.0), rtol=1e-9)
    off = HydraulicAwareController(rig_with({**ALL_OFF, "pressure_feedback_v_per_bar": k}), design)
    off.bind_pressures(buf)
    step(off, 0.0)
    buf[0:12:2] += 1e5
    assert np.all(step(off, 0.0) == 0.0)


def test_stream_derivatives_from_a_ramp_without_preview(design):
    """A stream (no derivatives given) ramping at c m/s: the feedforward settles to the
    volts of velocity c (first-order filter at 30 Hz, a = 0.17 a cycle: after 150 cycles
    within (1 - a)^149 = 6e-13 of it; 1e-6 leaves room for the differences' rounding); switched off, a stream gets no feedforward."""
    c = 0.03
    ctl = ff_only(design, stream_derivatives=True)
    ref = ff_only(design)
    zero = np.zeros(6)
    y0 = np.full(6, 1.5)
    for k in range(150):
        y = y0 + c * k * 1e-3
        volts = ctl.update(y, zero, y, zero, zero).copy()
    np.testing.assert_allclose(volts, step(ref, c), rtol=1e-6)
    off = ff_only(design)
    for k in range(5):
        y = y0 + c * k * 1e-3
        assert np.all(off.update(y, zero, y, zero, zero) == 0.0)
    # a trajectory that gives derivatives is followed by them, not by its differences
    traj = ff_only(design, stream_derivatives=True)
    for k in range(60):
        y = y0 + c * k * 1e-3
        volts = traj.update(y, np.full(6, 0.01), y, np.full(6, 0.01), zero).copy()
    np.testing.assert_allclose(volts, step(ref, 0.01), rtol=RTOL)


# ---------------------------------------------------------------------------------------------
# Missing and non-finite pressures, non-finite inputs

def test_missing_chamber_transducers_switch_the_pressure_parts_off(design):
    rig = rig_with({"pressure_feedback": True, "flow_feedforward": True,
                    "load_pressure_compensation": True}, channels=NO_CHAMBERS)
    ctl = HydraulicAwareController(rig, design)
    assert not ctl.pressure_feedback
    assert "a1" in ctl.disabled["pressure_feedback"]
    assert "nominal static load" in ctl.disabled["measured_load_pressure"]
    buf = np.full(14, np.nan)
    buf[12], buf[13] = 100e5, 3e5
    ctl.bind_pressures(buf)
    out = step(ctl, 0.05)
    assert np.all(np.isfinite(out)) and np.all(out > 0)
    assert ctl.nonfinite_cycles == 0


def test_missing_transducers_refused_when_required(design):
    rig = rig_with({"require_pressures": True}, channels=NO_CHAMBERS)
    with pytest.raises(ValueError, match="no transducer for a1, b1"):
        HydraulicAwareController(rig, design)


def test_nonfinite_pressure_cycle_falls_back_to_the_nominal_load(design):
    """A NaN chamber pressure (a broken channel) in one cycle: that cycle uses the nominal
    static load, without pressure feedback; counted, never NaN volts."""
    settings = {**ALL_OFF, "flow_feedforward": True, "load_pressure_compensation": True,
                "pressure_feedback": True}
    ctl = HydraulicAwareController(rig_with(settings), design)
    nominal = HydraulicAwareController(rig_with(settings, channels=NO_CHAMBERS), design)
    nb = np.full(14, np.nan)
    nb[12], nb[13] = 105e5, 3e5  # the same supply and return as ctl's
    nominal.bind_pressures(nb)
    buf = pressures(40e5, 30e5)
    ctl.bind_pressures(buf)
    step(ctl, 0.05)
    buf[3] = np.nan
    out = step(ctl, 0.05)
    assert ctl.pressure_fallback_cycles == 1 and ctl.nonfinite_cycles == 0
    np.testing.assert_allclose(out, step(nominal, 0.05), rtol=RTOL)
    unbound = HydraulicAwareController(rig_with(settings), design)  # never bound: NaN buffer
    assert np.all(np.isfinite(step(unbound, 0.05)))
    assert unbound.pressure_fallback_cycles == 1


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_nonfinite_input_leaves_the_filters_untouched(design):
    """A NaN command in the middle of a stream: that cycle is nulled by the base class and the
    stream and pressure filters go on as if it had not come."""
    settings = {"stream_derivatives": True, "pressure_feedback": True}
    a = HydraulicAwareController(rig_with(settings), design)
    b = HydraulicAwareController(rig_with(settings), design)
    zero = np.zeros(6)
    pa, pb = pressures(40e5, 30e5), pressures(40e5, 30e5)
    a.bind_pressures(pa)
    b.bind_pressures(pb)
    for k in range(20):
        y = np.full(6, 1.5 + 0.02 * k * 1e-3)
        pa[0], pb[0] = 40e5 + 1e4 * k, 40e5 + 1e4 * k
        if k == 10:
            bad = y.copy()
            bad[3] = np.nan
            assert np.all(a.update(y, zero, bad, zero, zero) == 0.0)
        va = a.update(y, zero, y, zero, zero).copy()
        vb = b.update(y, zero, y, zero, zero).copy()
        np.testing.assert_array_equal(va, vb)
    assert a.nonfinite_cycles == 1 and b.nonfinite_cycles == 0


def test_config_refuses_a_bad_gain_and_an_unknown_key():
    with pytest.raises(ConfigError, match="pressure_feedback_v_per_bar"):
        rig_with({"pressure_feedback_v_per_bar": -1.0})
    with pytest.raises(ConfigError, match="pressure_feedback_v_per_bar"):
        rig_with({"pressure_feedback_v_per_bar": math.nan})
    with pytest.raises(ConfigError, match="flow_feedforward"):
        rig_with({"flow_feedforward": 1})
    with pytest.raises(ConfigError, match="bogus"):
        rig_with({"bogus": 1.0})


# ---------------------------------------------------------------------------------------------
# A short lockstep SIL run against PD at its best quiet gain


@pytest.fixture(scope="module")
def short_runs(motion_bed):
    """paper-angular for 10 s (the shortest run with a whole-period window after the 5 s
    settle), seed 0, both laws through the daemon's loop and supervisor."""
    from stewartd.rig.loader import load_rig
    from stewartd.runtime.sim import run_scenario
    from stewartd.studies.scenario import load_scenario

    sc = load_scenario("paper-angular")
    pd_rig = load_rig(MOTION_BED, [f"controller.kp_n_m={PD_BEST_KP}"])
    pd = run_scenario(pd_rig, sc, "pd", seed=0, duration_s=10.0).summary
    hyd = run_scenario(motion_bed, sc, "hydraulic-aware", seed=0, duration_s=10.0).summary
    return pd, hyd


#: PD's best quiet position gain on the motion bed (docs/benchmarks.md: quieter than 0.5 V rms
#: above 5 Hz, no fault, on paper-angular at seeds 0-2)
PD_BEST_KP = 4.0e6


def test_sil_tracks_the_paper_sine_better_than_best_pd(short_runs):
    pd, hyd = short_runs
    assert not hyd["faults"] and hyd["final_state"] == "ENGAGED"
    assert hyd["nonfinite_cycles"] == 0
    # measured over 30 s: 0.3 mm against PD's 2 to 3 mm; a factor 4 leaves room for the
    # shorter window and the seed without letting a lost feedforward pass (PD's own figure)
    assert hyd["leg_rms_error_m"] < 0.25 * pd["leg_rms_error_m"]
    for axis in ("roll", "pitch", "yaw"):
        amp, lag = hyd[axis]["amplitude_error"], hyd[axis]["phase_lag_deg"]
        # issue 12's targets at 0.6 Hz (3 %, 5 deg) and 0.2 Hz (1 %, 2 deg), as measured
        assert abs(amp[1]) < 0.03 and abs(lag[1]) < 5.0, (axis, amp, lag)
        assert abs(amp[0]) < 0.01 and abs(lag[0]) < 2.0, (axis, amp, lag)
        assert abs(lag[1]) < abs(pd[axis]["phase_lag_deg"][1])
    assert hyd["valve_v_rms_above_5hz"] < 0.5  # quiet valves (issue 12)


# ---------------------------------------------------------------------------------------------
# The pressure feedback's gain goes with the loop rate (a delay-limited loop)


@pytest.mark.parametrize("rate_hz, scale", [(250.0, 0.25), (500.0, 0.5), (1000.0, 1.0),
                                            (2000.0, 1.0)])
def test_pressure_feedback_gain_is_scaled_below_the_rate_it_is_set_for(design, rate_hz, scale):
    data = tomllib.loads(MOTION_BED.read_text())
    data["loop"]["rate_hz"] = rate_hz
    data["controller"]["hydraulic"]["pressure_feedback_v_per_bar"] = 0.2
    ctl = HydraulicAwareController(parse_rig(data, "test"), design)
    assert ctl.pressure_feedback_v_per_bar == pytest.approx(0.2 * scale, rel=1e-12)
    hy = ctl.rig.hydraulics
    assert ctl.kpf_v_per_n == pytest.approx(0.2 * scale / 1e5 / hy.piston_area_m2, rel=1e-12)
    if scale < 1.0:  # said, as the daemon logs a law's degraded parts
        said = ctl.disabled["pressure_feedback_gain"]
        assert f"{0.2 * scale:.3g} V/bar at {rate_hz:g} Hz" in said and "1000 Hz" in said, said
    else:
        assert "pressure_feedback_gain" not in ctl.disabled


def _engage_and_hold(rig, hold_s=2.0):
    """Engage the simulated rig from its settled pose, hold 2 s at neutral: the final state, the
    fault if any and the largest valve RMS over the hold (V)."""
    from stewartd.runtime.assembly import assemble
    from stewartd.runtime.loop import State

    asm = assemble(rig, "sil", controller="hydraulic-aware", lockstep=True)
    loop, n = asm.loop, 0
    try:
        while loop.state is not State.STANDBY and n < 1000:
            asm.step()
            n += 1
        loop.engage()
        for _ in range(int(15.0 / asm.period_s)):
            asm.step()
            if loop.state is State.FAULT or (loop.state is State.ENGAGED and not loop.busy):
                break
        volts = []
        for _ in range(int(hold_s / asm.period_s)):
            if loop.state is State.FAULT:
                break
            asm.step()
            volts.append(asm.board.truth.valve_v.copy())
        rms = float(np.std(volts, axis=0).max()) if volts else math.inf
        return loop.state, loop.fault, rms
    finally:
        asm.close()


def test_at_250_hz_with_an_ad_latency_the_scaled_gain_holds_and_the_full_one_does_not():
    """The prototype at 250 Hz with one sample of AD latency (8 ms from sample to the end of
    its hold): with the gain scaled (0.05 V/bar) it engages and holds still (0.030 V rms
    measured); with the full 0.2 V/bar (pressure_feedback_rate_hz = 250: no scaling) the
    pressure loop oscillates and the supervisor stops it (measured: chamber B1 at 114.5 bar
    0.6 s into the engage). A hold RMS below 0.2 V is quiet with room; the oscillation is
    several volts or a fault."""
    from stewartd.rig.loader import load_rig
    from tests.conftest import RIG_FILES

    sets = ["loop.rate_hz=250", "sil.ad_delay_samples=1"]
    state, fault, rms = _engage_and_hold(load_rig(RIG_FILES["prototype"], sets))
    assert state.name == "ENGAGED" and fault is None and rms < 0.2, (state, fault, rms)
    full = load_rig(RIG_FILES["prototype"], sets + ["controller.hydraulic.pressure_feedback_rate_hz=250"])
    state, fault, rms = _engage_and_hold(full)
    assert state.name == "FAULT" or rms > 1.0, (state, fault, rms)
