"""The SIL plant against hand calculations from docs/rigs.md and against physics (flow balance,
static equilibrium, oil mass conservation). Every run is lockstep on the simulated clock."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import fsolve

from hal.sil import Fault, HydraulicPlant, PlantOverrides
from hal.sil import kernel as K
from hal.sil.stand import LegTestStand
from stewartd.rig import dynamics as dyn
from stewartd.rig.dynamics import nominal_body
from stewartd.rig.kinematics import solver_of

DT = 1e-3  # the control period the plant is stepped with


def run(plant, valve_v, seconds, record=None):
    out = []
    for _ in range(int(round(seconds / DT))):
        plant.step(valve_v, DT)
        if record:
            out.append(record(plant))
    return np.array(out)


# -- hover ------------------------------------------------------------------------------------


def test_hover_pressures_carry_the_static_leg_load(motion_bed):
    plant = HydraulicPlant(motion_bed, seed=0)
    t = plant.truth
    h = motion_bed.hydraulics
    # Hand calculation: m g L0 / (6 z0) = 3985 N on each leg, plus each rod's 9 kg along its
    # leg (9 * 9.81 * z0 / L0 = 72 N): 4057 N.
    nz = motion_bed.neutral_height_m / motion_bed.legs.neutral_length_m
    hand = 2000 * 9.80665 / (6 * nz) + 9.0 * 9.80665 * nz
    np.testing.assert_allclose(plant.static_leg_loads_n(), hand, rtol=1e-9)
    force = t.pressure_a_pa * h.piston_area_m2 - t.pressure_b_pa * h.annulus_area_m2
    np.testing.assert_allclose(force, hand, rtol=1e-6)
    # Both chambers near half the supply pressure (56 bar here), nowhere near the 9 bar that
    # the load alone would need on the piston area.
    half = 0.5 * (t.supply_pa + h.tank_pa)
    assert np.all(np.abs(t.pressure_a_pa - half) < 12e5)
    assert np.all(np.abs(t.pressure_b_pa - half) < 12e5)
    assert np.all(t.pressure_a_pa > 3 * hand / h.piston_area_m2)


def test_null_bias_is_about_one_da_step(motion_bed):
    plant = HydraulicPlant(motion_bed, seed=0)
    step = motion_bed.io.da_step_v
    bias = plant.null_bias_v()
    assert np.all((0.3 * step < np.abs(bias)) & (np.abs(bias) < 2 * step))
    # The plant starts driven with the DA code nearest to that bias.
    np.testing.assert_allclose(plant.truth.valve_v, np.round(bias / step) * step, atol=1e-12)


def test_hover_with_null_bias_drifts_under_1mm_in_10s(motion_bed):
    plant = HydraulicPlant(motion_bed, seed=0)
    bias = plant.truth.valve_v.copy()  # the balancing bias, DA-quantised
    y0 = plant.truth.leg_lengths_m
    run(plant, bias, 10.0)
    t = plant.truth
    assert np.all(np.abs(t.leg_lengths_m - y0) < 1e-3)
    assert abs(t.pose[2]) < 1e-3


def steady_creep_model(rig, load_n, supply_pa):
    """Independent steady-state model of one leg creeping at 0 V: unknowns (pA, pB, v) with
    no net oil accumulating in either chamber and the forces balanced. Orifices by the plain
    square-root law with the underlap as the null opening, cross-piston leakage, and the
    configured friction law."""
    h, sil = rig.hydraulics, rig.sil
    kv = h.valve_flow_coefficient_m3_s_pa05 * h.valve_underlap_fraction
    AA, AB, pt, leak = h.piston_area_m2, h.annulus_area_m2, h.tank_pa, h.leakage_m3_s_pa
    ps = supply_pa

    def friction(v):
        s = h.friction_coulomb_n + (h.friction_static_n - h.friction_coulomb_n) * math.exp(-(v / h.friction_stribeck_speed_m_s) ** 2)
        return s * math.tanh(v / sil.friction_smoothing_m_s) + h.friction_viscous_n_s_m * v

    def equations(x):
        pa, pb, v_mm = x
        v = v_mm * 1e-3
        qa = kv * math.sqrt(ps - pa) - kv * math.sqrt(pa - pt) - leak * (pa - pb) - AA * v
        qb = kv * math.sqrt(ps - pb) - kv * math.sqrt(pb - pt) + leak * (pa - pb) + AB * v
        force = pa * AA - pb * AB - friction(v) - load_n
        return [qa * 1e7, qb * 1e7, force * 1e-3]

    mid = 0.5 * (ps + pt)
    pa, pb, v_mm = fsolve(equations, [mid, mid, 0.1], xtol=1e-12)
    return v_mm * 1e-3


def test_creep_at_zero_volts_is_physics(motion_bed):
    # At exactly 0 V the asymmetric cylinder's null pressures push more than the load: the
    # platform rises slowly. Compare with the independent steady-flow model above.
    plant = HydraulicPlant(motion_bed, seed=0)
    load = float(plant.static_leg_loads_n()[0])
    y = run(plant, np.zeros(6), 10.0, record=lambda p: p.truth.leg_lengths_m.copy())
    measured = (y[-1] - y[5000]) / 5.0  # m/s over the last 5 s (settled)
    expected = steady_creep_model(motion_bed, load, plant.truth.supply_pa)
    assert expected > 0
    # 20 %: the model neglects the platform's coupling and the orifices' linear region.
    np.testing.assert_allclose(measured, expected, rtol=0.2)
    heave_rate = (plant.truth.pose[2]) / 10.0
    assert 0.1e-3 < heave_rate < 0.3e-3  # docs/rigs.md/issue: about 0.2 mm/s


# -- one leg ----------------------------------------------------------------------------------


def test_free_speed_extending_and_retracting(motion_bed):
    # Hand calculation, tank at zero, no load: with flow K sqrt(dp) through each land,
    # extending: A_A ps = v^2 (A_A^3 + A_B^3) / K^2; retracting: A_B ps = v^2 (...) / K^2.
    h = motion_bed.hydraulics
    K_land = h.valve_rated_flow_m3_s / math.sqrt(h.valve_rated_drop_pa / 2)
    cubes = h.piston_area_m2**3 + h.annulus_area_m2**3
    v_ext = K_land * math.sqrt(h.piston_area_m2 * h.supply_pa / cubes)
    v_ret = K_land * math.sqrt(h.annulus_area_m2 * h.supply_pa / cubes)
    assert v_ext == pytest.approx(0.18, abs=0.01) and v_ret == pytest.approx(0.14, abs=0.01)
    full = max(motion_bed.io.da_range_v)
    for volts, expected in ((full, v_ext), (-full, -v_ret)):
        stand = LegTestStand(motion_bed, mass_kg=5.0, load_n=0.0)
        for _ in range(300):
            stand.step(volts, DT)
        # 15 % (the issue's): the plant has 3 bar tank pressure, friction and the pump band.
        assert stand.state.velocity_m_s == pytest.approx(expected, rel=0.15)


def oscillation_frequency_hz(signal, dt, periods=4):
    """Frequency from the first ``periods`` upward zero crossings of the signal about its
    final value (before Coulomb friction stops the ringing), interpolated between samples."""
    x = signal - signal[-len(signal) // 4:].mean()
    crossings = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))[: periods + 1]
    frac = -x[crossings] / (x[crossings + 1] - x[crossings])
    times = (crossings + frac) * dt
    return (len(times) - 1) / (times[-1] - times[0])


def test_one_leg_hydraulic_natural_frequency(rig):
    h = rig.hydraulics
    stroke = rig.legs.stroke_m
    x = 0.57 * stroke  # where docs/rigs.md puts the lowest frequency
    m = rig.payload.mass_kg / 6
    va = h.dead_volume_m3 + h.piston_area_m2 * x
    vb = h.dead_volume_m3 + h.annulus_area_m2 * (stroke - x)
    omega = math.sqrt(h.bulk_modulus_pa / m * (h.piston_area_m2**2 / va + h.annulus_area_m2**2 / vb))
    expected_hz = omega / (2 * math.pi)
    # docs/rigs.md: about 38 Hz on the motion bed, about 100 Hz on the prototype
    assert expected_hz == pytest.approx({"motion-bed": 38, "prototype": 100}[rig.rig.name], rel=0.05)
    stand = LegTestStand(rig, mass_kg=m, load_n=m * 9.80665, position_m=x)
    fine = 1e-4
    for _ in range(int(0.05 / fine)):  # settle on the load
        stand.step(0.0, fine)
    # A load step (8 kN, about 0.4 mm of oil spring) with the valve at null: the leg rings on
    # its oil columns, damped by the valve's null flow and by friction, whose 250 N Coulomb
    # part takes about 4 F_c / k = 0.05 mm of amplitude a cycle.
    stand.load_n += 8000.0
    pa = []
    for _ in range(int(0.12 / fine)):
        stand.step(0.0, fine)
        pa.append(stand.state.pressure_a_pa)
    ring = np.array(pa)
    assert np.ptp(ring) > 1e5  # it rings (more than 1 bar)
    # 20 % (the issue's): the formula ignores the rod's 9 kg and the valve's damping.
    assert oscillation_frequency_hz(ring, fine) == pytest.approx(expected_hz, rel=0.2)


def test_platform_heave_mode_follows_from_the_leg_stiffness(motion_bed):
    # The heave mode of the whole platform: 6 legs of stiffness k = beta (A_A^2/V_A + A_B^2/V_B)
    # along the legs, n_z = z0/L0 of each in heave: omega^2 = 6 k n_z^2 / (m + 6 m_rod n_z^2).
    h = motion_bed.hydraulics
    stroke = motion_bed.legs.stroke_m
    x = motion_bed.legs.neutral_length_m - motion_bed.legs.min_length_m
    va = h.dead_volume_m3 + h.piston_area_m2 * x
    vb = h.dead_volume_m3 + h.annulus_area_m2 * (stroke - x)
    k = h.bulk_modulus_pa * (h.piston_area_m2**2 / va + h.annulus_area_m2**2 / vb)
    nz = motion_bed.neutral_height_m / motion_bed.legs.neutral_length_m
    m = motion_bed.payload.mass_kg + 6 * h.rod_piston_mass_kg * nz**2
    expected_hz = math.sqrt(6 * k * nz**2 / m) / (2 * math.pi)
    assert 15 < expected_hz < 35  # docs/rigs.md: the motion bed's coupled modes lie near 15-32 Hz
    plant = HydraulicPlant(motion_bed, seed=0)
    bias = plant.truth.valve_v.copy()
    plant.set_external_wrench([0, 0, -10e3, 0, 0, 0])  # 10 kN pushed down onto the platform
    w = run(plant, bias, 0.15, record=lambda p: p.truth.pose_rate[2])
    assert np.ptp(w) > 5e-3  # rings at more than 5 mm/s peak to peak
    assert oscillation_frequency_hz(w, DT) == pytest.approx(expected_hz, rel=0.2)


# -- supply -----------------------------------------------------------------------------------


def test_six_legs_at_full_opening_drain_the_accumulator_then_recover(motion_bed):
    h = motion_bed.hydraulics
    plant = HydraulicPlant(motion_bed, seed=0)
    bias = plant.truth.valve_v.copy()
    full = np.full(6, max(motion_bed.io.da_range_v))
    oil0 = plant.truth.accumulator_oil_m3
    pump0 = plant.flow_integrals[13]
    rec = run(plant, full, 1.0, record=lambda p: (p.truth.supply_pa, p.truth.accumulator_oil_m3,
                                                    *p.truth.leg_velocities_m_s))
    supply, oil, legv = rec[:, 0], rec[:, 1], rec[:, 2:]
    # Over the first 0.2 s the accumulator gives oil (the flow balance over the whole second
    # is checked below).
    n = 200
    given = oil0 - oil[n - 1]
    assert given > 0.3e-3  # it drained noticeably (0.3 l in 0.2 s)
    # Supply pressure from the gas law at that oil volume (polytropic, absolute pressures).
    pre = h.accumulator_precharge_pa + 101325
    v_gas = h.accumulator_gas_volume_m3 - oil[n - 1]
    p_gas = pre * (h.accumulator_gas_volume_m3 / v_gas) ** h.accumulator_polytropic_index - 101325
    assert supply[n - 1] == pytest.approx(p_gas, rel=0.01)
    # 70 l/min cannot feed 6 legs at 0.17 m/s: once the accumulator is empty the supply falls
    # below the precharge and the legs run at the pump's flow, 70 l/min / (6 A_A) = 0.044 m/s.
    assert supply[-1] < h.accumulator_precharge_pa
    v_pump = h.pump_flow_m3_s / (6 * h.piston_area_m2)
    assert legv[-100:].mean() == pytest.approx(v_pump, rel=0.1)
    # Valve draw minus accumulator minus pump balances to within the chambers' compressibility
    # (a few percent of the draw) over the whole second.
    pumped = plant.flow_integrals[13] - pump0
    drawn_all = h.piston_area_m2 * legv.sum() * DT
    assert drawn_all == pytest.approx(pumped + (oil0 - oil[-1]), rel=0.05)
    # Valves back to null: the pump refills the accumulator in about deficit / 70 l/min.
    deficit = oil0 - plant.truth.accumulator_oil_m3
    refill_s = deficit / h.pump_flow_m3_s
    rec = run(plant, bias, refill_s + 1.5, record=lambda p: p.truth.supply_pa)
    assert rec[int(0.5 * refill_s / DT)] < h.supply_pa - 10e5  # still refilling halfway
    assert rec[-1] > h.supply_pa - h.pump_cutoff_band_pa  # back in the compensator band


def test_supply_loss_fault_drains_the_supply(motion_bed):
    plant = HydraulicPlant(motion_bed, seed=0, faults=[Fault("supply_loss", at_s=0.1)])
    bias = plant.truth.valve_v.copy()
    run(plant, bias, 0.1)
    before = plant.truth.supply_pa
    run(plant, bias + 2.0, 2.0)  # legs extending draw the accumulator dry with no pump
    assert plant.truth.supply_pa < 0.5 * before
    assert any(f.kind == "supply_loss" for f in plant.active_faults)


# -- sensors and faults -----------------------------------------------------------------------


def lvdt_volts(rig, y):
    lo, hi = rig.io.lvdt_range_v
    return lo + (y - rig.legs.min_length_m) / rig.legs.stroke_m * (hi - lo)


def test_channels_are_quantised_and_mapped(motion_bed):
    plant = HydraulicPlant(motion_bed, seed=1)
    step = 20.0 / 4096
    assert motion_bed.io.ad_step_v == step and motion_bed.io.da_step_v == step
    v = plant.read()
    assert v.shape == (20,)
    codes = (v - motion_bed.io.ad_range_v[0]) / step
    np.testing.assert_allclose(codes, np.round(codes), atol=1e-9)
    t = plant.truth
    # LVDTs: neutral (mid-stroke) reads 0 V, within noise and one step.
    np.testing.assert_allclose(v[:6], lvdt_volts(motion_bed, t.leg_lengths_m), atol=2 * step)
    # Pressures: 250 bar over 10 V; chamber A1, B1, ..., supply, return.
    scale = 10.0 / 250e5
    np.testing.assert_allclose(v[6:18:2], t.pressure_a_pa * scale, atol=3 * step)
    np.testing.assert_allclose(v[7:18:2], t.pressure_b_pa * scale, atol=3 * step)
    assert v[18] == pytest.approx(t.supply_pa * scale, abs=3 * step)
    assert v[19] == pytest.approx(motion_bed.hydraulics.tank_pa * scale, abs=3 * step)
    # DA: commands are clipped to +/-10 V and quantised.
    plant.step([12.0, -12.0, 0.3, 1e-3, -7.77, 0.0], DT)
    applied = plant.truth.valve_v
    np.testing.assert_allclose((applied + 10) / step, np.round((applied + 10) / step), atol=1e-9)
    assert applied[0] == pytest.approx(10 - step) and applied[1] == -10.0
    assert abs(applied[2] - 0.3) <= step / 2 and abs(applied[4] + 7.77) <= step / 2


def test_each_fault_shows_on_its_channel(motion_bed):
    faults = [Fault("lvdt_break", at_s=0.05, leg=3), Fault("lvdt_stuck", at_s=0.05, leg=2),
              Fault("valve_stuck", at_s=0.05, leg=5, offset_v=2.0),
              Fault("noise_burst", at_s=0.3, duration_s=0.1, rms_v=0.5)]
    plant = HydraulicPlant(motion_bed, seed=2, faults=faults)
    bias = plant.truth.valve_v.copy()
    run(plant, bias, 0.04)
    before = plant.read()
    run(plant, bias + 4.0, 0.1)  # all legs commanded to extend
    v = plant.read()
    rail = motion_bed.io.ad_range_v[0] + (2**12 - 1) * motion_bed.io.ad_step_v
    assert v[2] == rail  # wire break: channel at the rail
    assert v[1] == pytest.approx(before[1], abs=2 * motion_bed.io.ad_step_v)  # stuck
    assert v[0] > before[0] + 0.05  # a healthy leg moved (and its channel shows it)
    t = plant.truth
    assert t.spool[4] == pytest.approx(0.2, abs=0.01)  # leg 5's spool stuck at 2 V of 10
    assert t.spool[0] == pytest.approx((bias[0] + 4.0) / 10, abs=0.01)
    # noise burst: the pressure channels scatter during the burst, not before or after
    def scatter(seconds):
        reads = np.array([plant.read() for _ in range(1)] + [
            (plant.step(bias, DT), plant.read())[1] for _ in range(int(seconds / DT))])
        return np.std(np.diff(reads[:, 6:18], axis=0))
    quiet = scatter(0.1)
    assert plant.truth.time_s < 0.3
    run(plant, bias, 0.3 - plant.truth.time_s + 0.01)
    loud = scatter(0.05)
    run(plant, bias, 0.1)
    after = scatter(0.05)
    assert loud > 10 * quiet and after < 3 * quiet


def test_bad_fault_and_step_are_refused(motion_bed):
    from hal.sil import PlantError

    with pytest.raises(PlantError, match="unknown fault kind"):
        Fault("leak", at_s=1.0)
    with pytest.raises(PlantError, match="leg must be 1..6"):
        Fault("lvdt_break", at_s=1.0, leg=7)
    plant = HydraulicPlant(motion_bed, seed=0)
    with pytest.raises(PlantError, match="six finite volts"):
        plant.step([0.0] * 5, DT)
    with pytest.raises(PlantError, match="six finite volts"):
        plant.step([0.0, 0.0, 0.0, 0.0, 0.0, float("nan")], DT)
    with pytest.raises(PlantError, match="positive time"):
        plant.step(np.zeros(6), 0.0)
    assert plant.truth.time_s == 0.0  # nothing moved


def test_watchdog_nulls_the_valves(motion_bed):
    plant = HydraulicPlant(motion_bed, seed=0)
    plant.step(np.full(6, 3.0), DT)
    run(plant, None, motion_bed.io.watchdog_s - 2 * DT)
    assert np.all(plant.truth.valve_v > 2.9)  # held until the watchdog time
    run(plant, None, 3 * DT)
    assert np.all(plant.truth.valve_v == 0.0)


def test_same_seed_same_run_different_seed_different_noise(motion_bed):
    def reads(seed):
        p = HydraulicPlant(motion_bed, seed=seed)
        return np.array([(p.step(np.full(6, 0.5), DT), p.read())[1] for _ in range(50)])

    a, b, c = reads(7), reads(7), reads(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_ad_delay_holds_back_the_samples(motion_bed):
    data = motion_bed.model_dump()
    data["sil"]["ad_delay_samples"] = 3
    data["sil"]["lvdt_noise_m"] = 0.0
    from stewartd.rig.loader import parse_rig

    delayed = HydraulicPlant(parse_rig(data, "delayed"), seed=0)
    data["sil"]["ad_delay_samples"] = 0
    prompt = HydraulicPlant(parse_rig(data, "prompt"), seed=0)
    out_d, out_p = [], []
    for _ in range(40):
        for p, out in ((delayed, out_d), (prompt, out_p)):
            p.step(np.full(6, 2.0), DT)
            out.append(p.read()[:6])
    np.testing.assert_array_equal(np.array(out_d)[10:], np.array(out_p)[7:-3])


# -- conservation and model consistency --------------------------------------------------------


def test_oil_mass_is_conserved_in_every_chamber(motion_bed):
    h = motion_bed.hydraulics
    plant = HydraulicPlant(motion_bed, seed=0)
    bias = plant.truth.valve_v.copy()

    def oil(p):
        t = p.truth
        x = t.leg_lengths_m - motion_bed.legs.min_length_m
        va = h.dead_volume_m3 + h.piston_area_m2 * x
        vb = h.dead_volume_m3 + h.annulus_area_m2 * (motion_bed.legs.stroke_m - x)
        beta = h.bulk_modulus_pa
        return np.concatenate([va * np.exp(t.pressure_a_pa / beta), vb * np.exp(t.pressure_b_pa / beta)])

    m0, f0 = oil(plant), plant.flow_integrals[:12]
    swept = np.zeros(12)
    for k in range(3000):  # 3 s of a sine on every valve, different phase per leg
        t = k * DT
        cmd = bias + 6.0 * np.sin(2 * np.pi * 0.7 * t + np.arange(6))
        plant.step(cmd, DT)
        if k % 100 == 0:
            swept = np.maximum(swept, np.abs(oil(plant) - m0))
    change = oil(plant) - m0
    flowed = plant.flow_integrals[:12] - f0
    assert np.all(swept > 5e-5)  # every chamber exchanged at least 0.05 l
    assert plant.flow_integrals[15] == 0.0  # no cavitation in this run
    # The bookkeeping is the flow the implicit step applied, weighted by exp(p / beta) at the
    # start of each substep; against V exp(p / beta) at the end the mismatch is second order
    # in the substep (measured: 2.6e-9 m^3 after 3 s): 1e-4 of the largest exchange.
    np.testing.assert_allclose(change, flowed, atol=1e-4 * swept.max())


def test_kernel_rigid_body_equals_stewartd_dynamics(motion_bed):
    rng = np.random.default_rng(5)
    par = HydraulicPlant._parameters(motion_bed, PlantOverrides(1.3, 0.8, (0.05, -0.1, 0.15)))
    body = dyn.BodyParameters(par[K.P_MASS], tuple(par[[K.P_IX, K.P_IY, K.P_IZ]]),
                              tuple(par[[K.P_CX, K.P_CY, K.P_CZ]]), par[K.P_G])
    limits = motion_bed.pose_limits.as_array()
    for _ in range(20):
        q = rng.uniform(-0.5, 0.5, 6) * limits
        qd = rng.uniform(-1, 1, 6) * 0.3
        R, dR = np.empty((3, 3)), np.empty((3, 3, 3))
        K.rotation(q[3], q[4], q[5], R, dR)
        M, h = np.empty((6, 6)), np.empty(6)
        K.rigid_body(q, qd, par, R, M, h)
        M_ref, C_ref, G_ref = dyn.workspace_terms(motion_bed, q, qd, body)
        np.testing.assert_allclose(M, M_ref, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(h, C_ref @ qd + G_ref, rtol=1e-10, atol=1e-8)
        y, n, J = np.empty(6), np.empty((3, 6)), np.empty((6, 6))
        K.legs(q, plant_B(motion_bed), plant_P(motion_bed), motion_bed.neutral_height_m, R, dR, y, n, J)
        np.testing.assert_allclose(J, solver_of(motion_bed).jacobian(q), atol=1e-13)


def plant_B(rig):
    return np.ascontiguousarray(rig.joints_m[0])


def plant_P(rig):
    return np.ascontiguousarray(rig.joints_m[1])


def test_overrides_change_the_plant_not_the_nominal_model(motion_bed):
    heavy = HydraulicPlant(motion_bed, seed=0, overrides=PlantOverrides(mass_scale=1.5))
    nominal = HydraulicPlant(motion_bed, seed=0)
    rod = 9.0 * 9.80665 * motion_bed.neutral_height_m / motion_bed.legs.neutral_length_m
    np.testing.assert_allclose(heavy.static_leg_loads_n() - rod,
                               1.5 * (nominal.static_leg_loads_n() - rod), rtol=1e-9)
    assert nominal_body(motion_bed).mass_kg == 2000.0
    assert heavy.truth.pose.tolist() == [0.0] * 6


def test_light_prototype_stays_stable_at_full_commands(prototype):
    plant = HydraulicPlant(prototype, seed=0)
    for k in range(1500):
        plant.step(np.full(6, 10.0 if (k // 250) % 2 == 0 else -10.0), DT)
        t = plant.truth
        assert np.all(np.isfinite(t.pose)) and np.all(np.abs(t.pose_rate) < 5)
    # bouncing between the cushions is allowed, going through them is not
    assert np.all(t.leg_lengths_m > prototype.legs.min_length_m - 0.02)
    assert np.all(t.leg_lengths_m < prototype.legs.max_length_m + 0.02)


def test_end_stops_and_pressure_limits_hold(motion_bed):
    # Full speed into both end stops: the cushions stop the legs within a few mm, chamber
    # pressures stay between the vapour floor and a little above the relief setting.
    h, legs = motion_bed.hydraulics, motion_bed.legs
    plant = HydraulicPlant(motion_bed, seed=0)
    lo, hi = [], []
    # six legs together run on the pump's 70 l/min: 0.066 m/s retracting, 0.044 m/s extending
    for volts, seconds in ((-10.0, 8.0), (10.0, 20.0)):
        for k in range(int(seconds / DT)):
            plant.step(np.full(6, volts), DT)
            if k % 5:
                continue
            t = plant.truth
            lo.append(min(t.pressure_a_pa.min(), t.pressure_b_pa.min()))
            hi.append(max(t.pressure_a_pa.max(), t.pressure_b_pa.max()))
            assert np.all(t.leg_lengths_m > legs.min_length_m - 0.005)
            assert np.all(t.leg_lengths_m < legs.max_length_m + 0.005)
        end = legs.min_length_m if volts < 0 else legs.max_length_m
        np.testing.assert_allclose(plant.truth.leg_lengths_m, end, atol=0.005)  # on the stop
    assert min(lo) >= motion_bed.sil.vapour_pressure_pa
    assert max(hi) < h.relief_pa + 5e5


# -- the robustness sweep's plant overrides ---------------------------------------------------


def test_sweep_overrides_scale_their_plant_parameters_only(motion_bed):
    nominal = HydraulicPlant._parameters(motion_bed, PlantOverrides())
    ov = PlantOverrides(friction_scale=2.0, valve_time_constant_scale=1.2, supply_pa=90e5)
    par = HydraulicPlant._parameters(motion_bed, ov)
    h = motion_bed.hydraulics
    assert par[K.P_FS] == 2.0 * h.friction_static_n and par[K.P_FC] == 2.0 * h.friction_coulomb_n
    assert par[K.P_FV] == 2.0 * h.friction_viscous_n_s_m
    assert par[K.P_TAU] == pytest.approx(1.2 * h.valve_time_constant_s, rel=1e-15)
    assert par[K.P_PSET] == 90e5
    changed = {K.P_FS, K.P_FC, K.P_FV, K.P_TAU, K.P_PSET}
    same = [i for i in range(K.N_PAR) if i not in changed]
    np.testing.assert_array_equal(par[same], nominal[same])  # the Stribeck speed among them


def test_a_slower_spool_lags_more(motion_bed):
    """The spool's first-order lag scales with its time constant: 63 % of a step at tau."""
    tau = motion_bed.hydraulics.valve_time_constant_s
    reached = {}
    for scale in (0.8, 1.2):
        plant = HydraulicPlant(motion_bed, seed=0, overrides=PlantOverrides(valve_time_constant_scale=scale))
        bias = plant.null_bias_v()
        plant.step(bias + 1.0, tau)
        reached[scale] = plant.truth.spool.copy()
    # after one nominal tau the faster spool is past 63 %, the slower short of it
    # (1 - exp(-1/0.8) = 0.71, 1 - exp(-1/1.2) = 0.57 of the way)
    assert np.all(reached[0.8] > reached[1.2])


def test_sensor_noise_scale_and_extra_delay(motion_bed):
    quiet = HydraulicPlant(motion_bed, seed=4, overrides=PlantOverrides(sensor_noise_scale=0.0))
    loud = HydraulicPlant(motion_bed, seed=4, overrides=PlantOverrides(sensor_noise_scale=20.0))
    for plant in (quiet, loud):
        plant.reads = []
        bias = plant.null_bias_v()
        for _ in range(200):
            plant.step(bias, DT)
            plant.reads.append(plant.read()[6:18])  # the chamber pressures
    assert np.ptp(np.array(quiet.reads), axis=0).max() < np.ptp(np.array(loud.reads), axis=0).min()

    plain = HydraulicPlant(motion_bed, seed=2)
    late = HydraulicPlant(motion_bed, seed=2, overrides=PlantOverrides(extra_delay_samples=1))
    bias = plain.null_bias_v()
    a, b = [], []
    for k in range(50):
        v = bias + 0.5 * math.sin(k / 5.0)
        plain.step(v, DT)
        late.step(v, DT)
        a.append(plain.read())
        b.append(late.read())
    # the same draws in the same order: the late plant's sample k is the plain one's k - 1
    np.testing.assert_array_equal(np.array(b[1:]), np.array(a[:-1]))


@pytest.mark.parametrize("field, value, words", [
    ("friction_scale", -1.0, "positive"), ("supply_pa", math.nan, "positive"),
    ("sensor_noise_scale", -0.5, ">= 0"), ("extra_delay_samples", 1.5, "whole number"),
    ("extra_delay_samples", True, "whole number")])
def test_a_bad_sweep_override_is_refused_by_name(field, value, words):
    from hal.sil import PlantError

    with pytest.raises(PlantError) as err:
        PlantOverrides(**{field: value})
    assert field in str(err.value) and words in str(err.value)
