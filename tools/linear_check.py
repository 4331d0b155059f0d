#!/usr/bin/env python3
"""Linearised stability of one leg's loop (stewartd.control.linear) for a few velocity gains, in each
modal mass of the nominal linkspace inertia M1_bar, with the viscous friction only (a leg in
motion) and with the friction's slope at rest (the SIL plant's Stribeck law smoothed over
sil.friction_smoothing_m_s).

Usage: python tools/linear_check.py [--config FILE] [--kp N_M] [--kv LIST]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hal.sil import HydraulicPlant  # noqa: E402
from stewartd.control.design import nominal_M1  # noqa: E402
from stewartd.control.linear import leg_loop_poles  # noqa: E402
from stewartd.rig.loader import load_rig  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config/motion-bed.toml"))
    ap.add_argument("--kp", type=float)
    ap.add_argument("--kv", default="2e5,1e5,5e4,2e4,0")
    args = ap.parse_args()
    rig = load_rig(args.config)
    kp = rig.controller.kp_n_m if args.kp is None else args.kp
    t = HydraulicPlant(rig).truth
    pressures = (t.supply_pa, float(t.pressure_a_pa[0]), float(t.pressure_b_pa[0]))
    masses = sorted(set(np.round(np.linalg.eigvalsh(nominal_M1(rig)), 1)))
    h = rig.hydraulics
    dampings = {"viscous only": h.friction_viscous_n_s_m,
                "friction slope at rest": h.friction_viscous_n_s_m
                + h.friction_static_n / rig.sil.friction_smoothing_m_s}
    print(f"{rig.rig.name}: Kp = {kp:g} N/m, filter {rig.estimator.cutoff_hz:g} Hz, one period of "
          f"delay, hover pressures A/B {pressures[1] / 1e5:.1f}/{pressures[2] / 1e5:.1f} bar")
    print("| damping | modal mass (kg) | " + " | ".join(f"Kv = {kv}" for kv in args.kv.split(",")) + " |")
    print("|---|---|" + "---|" * len(args.kv.split(",")))
    for label, b in dampings.items():
        for m in masses:
            cells = []
            for kv in args.kv.split(","):
                p = leg_loop_poles(rig, kp, float(kv), m, pressures, viscous_n_s_m=b)
                cells.append(("stable" if p.stable else f"UNSTABLE +{p.max_real_per_s:.1f}/s")
                             + f" ({p.dominant_hz:.1f} Hz)")
            print(f"| {label} | {m:.0f} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
