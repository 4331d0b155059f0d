#!/usr/bin/env python3
"""The SIL plant's physics against the hand calculations of docs/rigs.md, as a table.

Usage: python tools/plant_checks.py [--config FILE]

The same scenarios as tests/hal/sil/test_plant_physics.py (which assert them), printed with
their figures for the README and issue notes.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hal.sil import HydraulicPlant  # noqa: E402
from hal.sil.stand import LegTestStand  # noqa: E402
from stewartd.rig.loader import load_rig  # noqa: E402

DT = 1e-3


def zero_crossing_hz(x, dt, periods=4):
    x = x - x[-len(x) // 4:].mean()
    c = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))[: periods + 1]
    t = (c - x[c] / (x[c + 1] - x[c])) * dt
    return (len(t) - 1) / (t[-1] - t[0])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "config/motion-bed.toml"))
    rig = load_rig(parser.parse_args().config)
    h, legs = rig.hydraulics, rig.legs
    rows = []

    plant = HydraulicPlant(rig, seed=0)
    t = plant.truth
    nz = rig.neutral_height_m / legs.neutral_length_m
    hand = rig.payload.mass_kg * rig.payload.gravity_m_s2 / (6 * nz) + h.rod_piston_mass_kg * rig.payload.gravity_m_s2 * nz
    rows.append(("static leg load at neutral, m g L0 / 6 z0 + rod (N)", f"{hand:.0f}",
                 f"{(t.pressure_a_pa[0] * h.piston_area_m2 - t.pressure_b_pa[0] * h.annulus_area_m2):.0f}"))
    rows.append(("chamber pressures at hover, A / B (bar)", f"~{0.5 * (t.supply_pa + h.tank_pa) / 1e5:.0f} each",
                 f"{t.pressure_a_pa[0] / 1e5:.1f} / {t.pressure_b_pa[0] / 1e5:.1f}"))
    bias = plant.null_bias_v()
    rows.append(("null bias that holds the load (mV)", "about one DA step (4.9)",
                 f"{bias[0] * 1e3:.2f} (DA code {round(bias[0] / rig.io.da_step_v):+d})"))
    held = plant.truth.valve_v.copy()
    for _ in range(10000):
        plant.step(held, DT)
    rows.append(("drift over 10 s with that bias (mm)", "< 1", f"{plant.truth.pose[2] * 1e3:+.3f} heave"))
    plant = HydraulicPlant(rig, seed=0)
    for _ in range(10000):
        plant.step(np.zeros(6), DT)
    rows.append(("creep at exactly 0 V (mm/s, heave)", "about 0.2 (independent model)",
                 f"{plant.truth.pose[2] / 10 * 1e3:+.3f}"))

    K = h.valve_rated_flow_m3_s / math.sqrt(h.valve_rated_drop_pa / 2)
    cubes = h.piston_area_m2**3 + h.annulus_area_m2**3
    full = max(rig.io.da_range_v)
    for label, volts, area in (("extending", full, h.piston_area_m2), ("retracting", -full, h.annulus_area_m2)):
        stand = LegTestStand(rig, mass_kg=5.0)
        for _ in range(300):
            stand.step(volts, DT)
        rows.append((f"free speed {label}, valve fully open (m/s)",
                     f"{K * math.sqrt(area * h.supply_pa / cubes):.3f} (tank at 0)",
                     f"{abs(stand.state.velocity_m_s):.3f} (tank {h.tank_pa / 1e5:g} bar)"))

    x = 0.57 * legs.stroke_m
    m = rig.payload.mass_kg / 6
    va = h.dead_volume_m3 + h.piston_area_m2 * x
    vb = h.dead_volume_m3 + h.annulus_area_m2 * (legs.stroke_m - x)
    f_hand = math.sqrt(h.bulk_modulus_pa / m * (h.piston_area_m2**2 / va + h.annulus_area_m2**2 / vb)) / (2 * math.pi)
    stand = LegTestStand(rig, mass_kg=m, load_n=m * 9.80665, position_m=x)
    for _ in range(500):
        stand.step(0.0, 1e-4)
    stand.load_n += 8000.0
    ring = []
    for _ in range(1200):
        stand.step(0.0, 1e-4)
        ring.append(stand.state.pressure_a_pa)
    rows.append(("one leg's natural frequency at 0.57 stroke (Hz)", f"{f_hand:.1f}",
                 f"{zero_crossing_hz(np.array(ring), 1e-4):.1f}"))

    plant = HydraulicPlant(rig, seed=0)
    held = plant.truth.valve_v.copy()
    supply, speed = [], []
    for _ in range(1000):
        plant.step(np.full(6, full), DT)
        supply.append(plant.truth.supply_pa)
        speed.append(plant.truth.leg_velocities_m_s.mean())
    rows.append(("six legs fully open: supply after 0.2 s / 1 s (bar)", "accumulator drains in ~0.35 s",
                 f"{supply[199] / 1e5:.1f} / {supply[-1] / 1e5:.1f}"))
    rows.append(("six legs on the pump alone (m/s)", f"{h.pump_flow_m3_s / (6 * h.piston_area_m2):.3f}",
                 f"{np.mean(speed[-100:]):.3f}"))
    t_rec = None
    for k in range(5000):
        plant.step(held, DT)
        if plant.truth.supply_pa > h.supply_pa - h.pump_cutoff_band_pa:
            t_rec = (k + 1) * DT
            break
    deficit = (HydraulicPlant(rig, seed=0).truth.accumulator_oil_m3)
    rows.append(("supply recovery after closing (s)", f"~{deficit / h.pump_flow_m3_s:.2f} (refill at pump flow)",
                 f"{t_rec:.2f}" if t_rec else "not within 5 s"))

    width = max(len(r[0]) for r in rows)
    print(f"{rig.rig.name}: SIL plant against hand calculations")
    print(f"| {'quantity':{width}} | hand calculation | plant |")
    print(f"|{'-' * (width + 2)}|---|---|")
    for r in rows:
        print(f"| {r[0]:{width}} | {r[1]} | {r[2]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
