"""The linearised leg loop against a hand calculation and against the SIL finding."""

from __future__ import annotations

import math

import pytest

from stewartd.control.linear import leg_loop_poles


def test_open_loop_mode_is_the_hydraulic_natural_frequency(motion_bed):
    # Kp = Kv = 0: what is left oscillating is the oil-column mode of docs/rigs.md,
    # sqrt(beta/m (A_A^2/V_A + A_B^2/V_B)), here at mid-stroke with a sixth of the mass.
    h = motion_bed.hydraulics
    x = 0.5 * motion_bed.legs.stroke_m
    m = motion_bed.payload.mass_kg / 6
    va = h.dead_volume_m3 + h.piston_area_m2 * x
    vb = h.dead_volume_m3 + h.annulus_area_m2 * (motion_bed.legs.stroke_m - x)
    hand = math.sqrt(h.bulk_modulus_pa / m * (h.piston_area_m2**2 / va + h.annulus_area_m2**2 / vb)) / (2 * math.pi)
    p = leg_loop_poles(motion_bed, 0.0, 0.0, m)
    # 2 %: the linear model adds the valve's tiny flow-pressure coefficient and leakage
    assert p.dominant_hz == pytest.approx(hand, rel=0.02)


def test_paper_velocity_gain_is_unstable_and_the_baseline_is_not(motion_bed):
    # In the light linkspace mode (495 kg, the smallest eigenvalue of M1_bar) with viscous
    # friction only: the paper's Kv = 2e5 N s/m is unstable near 26 Hz, the config's 2e4 is
    # stable; the SIL runs agree (tests/stewartd/runtime/test_sim.py).
    kp = motion_bed.controller.kp_n_m
    paper = leg_loop_poles(motion_bed, kp, 2e5, 495.4)
    tuned = leg_loop_poles(motion_bed, kp, motion_bed.controller.kv_n_s_m, 495.4)
    assert not paper.stable and 20 < paper.dominant_hz < 32
    assert tuned.stable


def test_friction_damping_stabilises_what_viscous_friction_does_not(motion_bed):
    # The heaviest mode (2263 kg) at hover is unstable with viscous friction alone for any
    # Kv >= 0 at Kp = 1.5e6; the friction's slope at rest (F_s / v_smoothing) damps it.
    h = motion_bed.hydraulics
    slope = h.friction_viscous_n_s_m + h.friction_static_n / motion_bed.sil.friction_smoothing_m_s
    assert not leg_loop_poles(motion_bed, 1.5e6, 0.0, 2263.3).stable
    assert leg_loop_poles(motion_bed, 1.5e6, 0.0, 2263.3, viscous_n_s_m=slope).stable
