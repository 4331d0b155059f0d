"""The rig summary that ``stewartctl config check`` and ``stewartd --check`` print."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from stewartd.rig.bounds import m1_bounds
from stewartd.rig.dynamics import gravity
from stewartd.rig.kinematics import inverse, jacobian

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


def rig_summary(rig: RigConfig) -> dict[str, Any]:
    """Plain data (JSON-ready, SI units) describing a validated rig."""
    neutral = np.zeros(6)
    lengths = inverse(rig, neutral)
    J = jacobian(rig, neutral)
    static_n = np.linalg.solve(J.T, gravity(rig, neutral))
    sv = np.linalg.svd(J, compute_uv=False)
    b = m1_bounds(rig)
    pl = rig.pose_limits
    return {
        "name": rig.rig.name,
        "description": rig.rig.description,
        "geometry": rig.geometry.kind,
        "neutral_height_m": rig.neutral_height_m,
        "neutral_leg_lengths_m": lengths.tolist(),
        "neutral_condition_number": float(sv[0] / sv[-1]),
        "stroke_m": [rig.legs.min_length_m, rig.legs.max_length_m],
        "leg_margin_m": rig.workspace.leg_margin_m,
        "pose_limits": {"surge_m": pl.surge_m, "sway_m": pl.sway_m, "heave_m": pl.heave_m,
                        "roll_deg": pl.roll_deg, "pitch_deg": pl.pitch_deg, "yaw_deg": pl.yaw_deg},
        "payload": {"mass_kg": rig.payload.mass_kg,
                    "inertia_kg_m2": list(rig.payload.inertia_kg_m2),
                    "com_offset_m": list(rig.payload.com_offset_m)},
        "static_leg_force_n": static_n.tolist(),
        "m1_bounds": {
            "sigma_lo_kg": b.sigma_lo, "sigma_hi_kg": b.sigma_hi,
            "pose_lo": b.pose_lo.tolist(), "pose_hi": b.pose_hi.tolist(),
            "poses_sampled": b.poses_sampled, "method": b.method,
            "nominal_neutral_eigenvalues_kg": list(b.nominal_neutral),
        },
        "force_scale_n_per_v": rig.force_scale_n_per_v,
        "loop_rate_hz": rig.loop.rate_hz,
    }


def _pose_text(pose: Sequence[float]) -> str:
    t = [f"{v * 1e3:+.0f}" for v in pose[:3]]
    a = [f"{math.degrees(v):+.1f}" for v in pose[3:]]
    return f"[{', '.join(t)}] mm [{', '.join(a)}] deg"


def format_summary(s: dict[str, Any], source: str = "") -> str:
    pl = s["pose_limits"]
    p = s["payload"]
    b = s["m1_bounds"]
    legs = s["neutral_leg_lengths_m"]
    forces = s["static_leg_force_n"]
    lines = [
        f"rig           {s['name']}: {s['description']}" + (f"  ({source})" if source else ""),
        f"neutral pose  platform frame {s['neutral_height_m']:.4f} m above the base; "
        f"J condition number {s['neutral_condition_number']:.2f}",
        "leg lengths   " + " ".join(f"{v:.4f}" for v in legs) + " m at neutral",
        f"stroke        {s['stroke_m'][0]:.3f} .. {s['stroke_m'][1]:.3f} m; commands kept "
        f"{s['leg_margin_m'] * 1e3:.0f} mm inside",
        f"pose limits   surge/sway/heave +/-{pl['surge_m'] * 1e3:.0f}/{pl['sway_m'] * 1e3:.0f}/"
        f"{pl['heave_m'] * 1e3:.0f} mm, roll/pitch/yaw +/-{pl['roll_deg']:g}/{pl['pitch_deg']:g}/"
        f"{pl['yaw_deg']:g} deg (each alone; combinations are checked in leg space)",
        f"payload       {p['mass_kg']:g} kg, Ix/Iy/Iz {'/'.join(f'{v:g}' for v in p['inertia_kg_m2'])} "
        f"kg m^2, centre of mass {p['com_offset_m']} m",
        "static load   " + " ".join(f"{v:.0f}" for v in forces) + " N a leg at neutral",
        f"M1 bounds     sigma_lo {b['sigma_lo_kg']:.1f} kg at {_pose_text(b['pose_lo'])}",
        f"              sigma_hi {b['sigma_hi_kg']:.1f} kg at {_pose_text(b['pose_hi'])}",
        f"              over {b['poses_sampled']} reachable poses and the uncertainty set "
        f"({b['method']})",
        f"M1_bar        eigenvalues {b['nominal_neutral_eigenvalues_kg'][0]:.1f} .. "
        f"{b['nominal_neutral_eigenvalues_kg'][1]:.1f} kg (neutral pose, nominal payload)",
        f"valve scale   {s['force_scale_n_per_v']:.1f} N/V; loop {s['loop_rate_hz']:g} Hz",
    ]
    return "\n".join(lines)
