"""A rig whose board carries another AD layout (an aux channel first, pressures on the A
chambers and the supply only, no return-line transducer) runs end to end in SIL, and measures
what the paper's layout measures where both have the transducer."""

from __future__ import annotations

import numpy as np
import pytest

from stewartd.rig.layout import PRESSURES
from stewartd.rig.loader import parse_rig
from stewartd.runtime.sim import run_scenario
from stewartd.runtime.supervisor import CycleMeasurement, Supervisor
from stewartd.studies.scenario import load_scenario

OTHER = ["aux_oil_temp", *(f"lvdt{i}" for i in range(1, 7)), *(f"a{i}" for i in range(1, 7)),
         "supply"]


def other_layout(rig):
    data = rig.model_dump()
    data["io"]["ad_channels"] = OTHER
    data["io"]["pressure_channels"] = None
    return parse_rig(data, "other-layout")


def test_the_layout_object_owns_the_slices(motion_bed):
    layout = other_layout(motion_bed).channel_layout
    assert layout.count == 14 and layout.aux == ("aux_oil_temp",)
    assert layout.lvdt_index.tolist() == [1, 2, 3, 4, 5, 6] and not layout.lvdt_contiguous
    assert layout.missing == (*(f"b{i}" for i in range(1, 7)), "return")
    assert layout.index("supply") == 13 and layout.index("return") is None


def test_a_run_with_another_layout_tracks_exactly_as_with_the_papers(motion_bed):
    """Same plant, same seed, same noise draws: the LVDTs read the same volts from other
    channels, so the loop computes the same commands to the last bit."""
    scenario = load_scenario("paper-angular")
    other = other_layout(motion_bed)
    a = run_scenario(motion_bed, scenario, "pd", duration_s=6.0)
    b = run_scenario(other, scenario, "pd", duration_s=6.0)
    assert b.summary["faults"] == [] and b.summary["final_state"] == "ENGAGED"
    np.testing.assert_array_equal(a.record.y_m, b.record.y_m)
    np.testing.assert_array_equal(a.record.valve_v, b.record.valve_v)
    assert b.summary["leg_rms_error_m"] == a.summary["leg_rms_error_m"]
    # and it tracks: PD at the paper's gains lags by about a fifth of a 1 deg sine (~7 mm rms)
    assert 0 < b.summary["leg_rms_error_m"] < 0.02


def test_the_pressures_it_lacks_are_nan_and_their_checks_go_with_them(motion_bed):
    from hal.sil.board import SilBoard
    from stewartd.control.channels import ChannelMap

    other = other_layout(motion_bed)
    board = SilBoard(other, seed=0, initial_pose=np.zeros(6))
    board.configure()
    volts = board.read().volts
    assert volts.shape == (14,)
    p = ChannelMap(other).pressures_pa(volts)
    present = [n in OTHER for n in PRESSURES]
    assert np.all(np.isnan(p[~np.array(present)])) and np.all(np.isfinite(p[np.array(present)]))
    # the same pressures as the paper's layout where both measure them (0.1 bar: the AD step
    # is 6 mbar and the two reads draw their noise in turn)
    std = SilBoard(motion_bed, seed=0, initial_pose=np.zeros(6))
    std.configure()
    q = ChannelMap(motion_bed).pressures_pa(std.read().volts)
    np.testing.assert_allclose(p[np.array(present)], q[np.array(present)], atol=0.1e5)
    board.close()
    std.close()
    sup = Supervisor(other)
    assert sup.unavailable == ()  # A chambers and the supply are there
    no_supply = other_layout(motion_bed).model_dump()
    no_supply["io"]["ad_channels"] = OTHER[:-1]
    assert Supervisor(parse_rig(no_supply, "x")).unavailable == ("supply_low",)


@pytest.mark.parametrize("chamber, faults", [(4, "A3"), (5, None)])
def test_the_chamber_check_watches_the_chambers_the_rig_measures(motion_bed, chamber, faults):
    """Index 4 of the 14 is A3 (measured here), 5 is B3 (not measured: NaN, never a fault)."""
    other = other_layout(motion_bed)
    sup = Supervisor(other)
    volts = np.zeros(other.channel_layout.count)
    volts[1:7] = 0.0  # every leg mid-stroke
    p = np.full(14, np.nan)
    p[np.array([n in OTHER for n in PRESSURES])] = 50e5
    if chamber == 5:
        p[5] = np.nan
    else:
        p[chamber] = other.supervisor.chamber_max_pa * 1.1
    y = np.full(6, other.legs.neutral_length_m)
    f = sup.check_cycle(CycleMeasurement(
        t_s=0.0, volts=volts, y_m=y, y_dot=np.zeros(6), pressures_pa=p, pose_meas=np.zeros(6),
        fk_ok=True, fk_reason="", pose_cmd=None, saturated=False, missed_streak=0, moving=False,
        watch_host=False))
    if faults is None:
        assert f is None
    else:
        assert f is not None and f.code == "chamber_pressure" and f.values["chamber"] == faults


def test_status_says_none_for_a_pressure_the_rig_does_not_measure(motion_bed):
    import json

    from stewartd.runtime.assembly import assemble

    asm = assemble(other_layout(motion_bed), "sil", lockstep=True)
    for _ in range(30):
        asm.step()
    st = asm.loop.status()
    asm.close()
    json.dumps(st, allow_nan=False)  # valid JSON: no NaN
    measured = [p is not None for p in st["pressures_pa"]]
    assert measured == [n in OTHER for n in PRESSURES]
    assert st["state"] == "STANDBY"
