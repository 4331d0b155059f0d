"""stewartctl's live views: the watch table a terminal gets (rich) and the plain text a pipe
gets, from one telemetry sample."""

from __future__ import annotations

import math

import numpy as np
from rich.console import Console

from stewartd.cli.stewartctl import format_watch, watch_table


def sample(pressures):
    header = {"meta": {"rig": "motion-bed", "state_codes": {"ENGAGED": 3, "FAULT": 5},
                       "fault_bits": ["leg_near_cushion", "angle_limit"]}}
    row = {"t_s": [12.5], "state": [5], "faults": [2],
           "pose_cmd": np.array([0.0, 0.0, 0.05, math.radians(1.0), 0.0, 0.0]),
           "pose_est": np.array([0.001, 0.0, 0.049, math.radians(0.98), 0.0, 0.0]),
           "y_m": np.full(6, 1.5), "y_dot_est": np.zeros(6), "valve_v": np.full(6, 0.25),
           "pressures_pa": pressures, "compute_s": [120e-6], "lateness_s": [30e-6]}
    return header, row


def test_the_watch_table_shows_state_fault_pose_legs_and_pressures():
    p = np.full(14, 80e5)
    p[1] = np.nan  # B1 not measured on this rig
    header, row = sample(p)
    console = Console(record=True, width=140, color_system=None)
    console.print(watch_table(header, row))
    text = console.export_text()
    assert "state FAULT" in text and "FAULT angle_limit" in text
    assert "+50.0" in text and "+49.0" in text and "+1.00" in text and "+0.98" in text
    assert "1.5000" in text and "+0.25" in text
    assert "80/-" in text  # A1 80 bar, B1 unmeasured
    assert "compute 120 us" in text


def test_the_plain_view_marks_an_unmeasured_pressure_too():
    p = np.full(14, 80e5)
    p[13] = np.nan
    p[12] = np.nan  # no supply transducer
    text = format_watch(*sample(p))
    assert "supply        - bar" in text and "80/80" in text
