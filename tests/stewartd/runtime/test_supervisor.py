"""Each supervisor check fires on the input that should trip it, and only then."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.control.trajectory import (
    MoveProfile,
    check_trajectory,
    quintic_min_duration_s,
    quintic_move_limits,
    sample,
)
from stewartd.rig.kinematics import solver_of
from stewartd.rig.loader import parse_rig
from stewartd.runtime.supervisor import (
    CommandRejected,
    CycleMeasurement,
    Reaction,
    Supervisor,
    check_move,
    check_move_duration,
)


def healthy(rig):
    """Inputs of a platform at neutral, at rest, with healthy pressures."""
    y = solver_of(rig).inverse(np.zeros(6))
    lo, hi = rig.io.lvdt_range_v
    volts = np.zeros(20)
    volts[:6] = lo + (y - rig.legs.min_length_m) / rig.legs.stroke_m * (hi - lo)
    pressures = np.full(14, 55e5)
    pressures[12] = 109e5
    return dict(t_s=1.0, volts=volts, y_m=y, y_dot=np.zeros(6), pressures_pa=pressures,
                pose_meas=np.zeros(6), fk_ok=True, fk_reason="", pose_cmd=np.zeros(6),
                saturated=False, missed_streak=0, moving=True, watch_host=False, y_cmd=y.copy())


def check(sup, **changes):
    args = healthy(sup.rig)
    args.update(changes)
    return sup.check_cycle(CycleMeasurement(**args))


def test_healthy_cycle_has_no_fault(motion_bed):
    sup = Supervisor(motion_bed)
    assert check(sup) is None and check(sup) is None


@pytest.mark.parametrize("code, change, reaction", [
    ("sensor_rail", lambda a, r: a["volts"].__setitem__(2, r.io.ad_range_v[0] + 4095 * r.io.ad_step_v), Reaction.STOP),
    ("leg_speed", lambda a, r: a["y_dot"].__setitem__(4, 0.25), Reaction.STOP),
    ("chamber_pressure", lambda a, r: a["pressures_pa"].__setitem__(7, 114e5), Reaction.PARK),
    ("supply_low", lambda a, r: a["pressures_pa"].__setitem__(12, 50e5), Reaction.STOP),
    ("angle_limit", lambda a, r: a["pose_meas"].__setitem__(4, math.radians(26)), Reaction.PARK),
    ("divergence", lambda a, r: a["pose_meas"].__setitem__(2, 0.04), Reaction.PARK),
], ids=lambda v: v if isinstance(v, str) else "")
def test_each_measured_check_fires(motion_bed, code, change, reaction):
    sup = Supervisor(motion_bed)
    check(sup)
    args = healthy(motion_bed)
    change(args, motion_bed)
    fault = sup.check_cycle(CycleMeasurement(**args))
    assert fault is not None and fault.code == code and fault.reaction == reaction
    assert fault.message and fault.values
    assert sup.history[-1] is fault


def test_fk_failure_and_near_cushion(motion_bed):
    sup = Supervisor(motion_bed)
    assert check(sup, fk_ok=False, fk_reason="no convergence").code == "fk_failed"
    sup = Supervisor(motion_bed)
    y = np.full(6, motion_bed.legs.max_length_m - 0.005)
    check(sup, y_m=y.copy(), y_cmd=y.copy())
    f = check(sup, y_m=y.copy(), y_cmd=y.copy())
    assert f.code == "leg_near_cushion" and f.values["margin_mm"] == pytest.approx(5.0)
    # at rest (not moving) near a stop is the settled platform, not a fault
    sup = Supervisor(motion_bed)
    assert check(sup, y_m=y.copy(), moving=False, y_cmd=None) is None


def test_jump_and_frozen_channel(motion_bed):
    sup = Supervisor(motion_bed)
    check(sup)
    y = healthy(motion_bed)["y_m"].copy()
    y[1] += 0.01  # 10 mm in 1 ms: impossible for a leg
    assert check(sup, y_m=y, y_cmd=y).code == "sensor_rate"
    # frozen: the command moves leg 1 steadily, its channel never changes
    sup = Supervisor(motion_bed)
    base = healthy(motion_bed)["y_m"]
    fault = None
    for k in range(1000):
        cmd = base.copy()
        cmd += 0.002 * k * 1e-3 * 1e3 / 1e3  # 2 mm/s on every leg
        y = base.copy()
        y[1:] = cmd[1:]  # legs 2-6 follow, leg 1 is stuck
        fault = check(sup, y_m=y, y_cmd=cmd, t_s=k * 1e-3) or fault
        if fault:
            break
    assert fault is not None and fault.code == "sensor_frozen" and fault.values["leg"] == 1


def test_saturation_and_deadline_streak_fire_at_their_limits(motion_bed):
    data = motion_bed.model_dump()
    data["supervisor"]["deadline_streak"] = 3  # the dedicated test that proves the fault fires
    rig = parse_rig(data, "strict")
    sup = Supervisor(rig)
    assert check(sup, missed_streak=3) is None
    assert check(sup, missed_streak=4).code == "deadline_streak"
    sup = Supervisor(rig)
    n = int(rig.supervisor.saturated_s * rig.loop.rate_hz)
    assert all(check(sup, saturated=True) is None for _ in range(n - 1))
    # the n-th or (n+1)-th cycle crosses 0.5 s depending on the float sum of 1 ms steps
    late = [check(sup, saturated=True) for _ in range(2)]
    assert any(f is not None and f.code == "saturated" for f in late)


def test_host_timeout_fades(motion_bed):
    sup = Supervisor(motion_bed)
    n = int(motion_bed.supervisor.host_timeout_s * motion_bed.loop.rate_hz)
    faults = [check(sup, watch_host=True) for _ in range(n + 1)]
    assert faults[-1].code == "host_timeout" and all(f is None for f in faults[:-2])
    # its own reaction: more than a hold (it moves, to neutral), less than a park
    assert faults[-1].reaction is Reaction.FADE and Reaction.HOLD < Reaction.FADE < Reaction.PARK
    sup.host_seen()
    assert check(sup, watch_host=True) is None


def test_most_severe_fault_wins_and_history_keeps_episodes(motion_bed):
    sup = Supervisor(motion_bed)
    check(sup)
    args = healthy(motion_bed)
    args["pose_meas"][2] = 0.04  # divergence: park
    args["pressures_pa"][12] = 10e5  # supply low: stop
    assert sup.check_cycle(CycleMeasurement(**args)).reaction == Reaction.STOP
    for _ in range(100):  # the same fault persisting is one episode in the history
        sup.check_cycle(CycleMeasurement(**healthy(motion_bed) | {"pressures_pa": args["pressures_pa"]}))
    assert len(sup.history) <= 2


def test_setpoint_rate_limit_and_move_check(motion_bed):
    sup = Supervisor(motion_bed)
    prev = np.full(6, 1.5)
    out = sup.limit_setpoint(prev + np.array([0.1, -0.1, 0, 0, 1e-5, 0]), prev)
    # at the speed profiles may ask for, below the supervisor's leg_speed fault threshold
    step = motion_bed.workspace.max_leg_speed_m_s / motion_bed.loop.rate_hz
    assert motion_bed.workspace.max_leg_speed_m_s < motion_bed.supervisor.max_leg_speed_m_s
    np.testing.assert_allclose(out - prev, [step, -step, 0, 0, 1e-5, 0])
    with pytest.raises(CommandRejected, match="leg"):
        check_move(motion_bed, [0, 0, 0.45, 0, 0, 0])
    with pytest.raises(CommandRejected, match="finite"):
        check_move(motion_bed, [0, 0, float("nan"), 0, 0, 0])
    check_move(motion_bed, [0, 0, 0.1, 0, 0, 0.1])


# The loop never hands the supervisor NaN (the board refuses non-finite volts); these pin its
# one-aggregate-per-check fast path to the elementwise numpy checks it replaced, NaN included:
# a numpy max or min with a NaN in it is NaN and trips nothing, an elementwise comparison skips
# the NaN entry only.
@pytest.mark.parametrize("nan_at", [0, 3, 5])
def test_nan_inputs_decide_as_the_elementwise_checks(motion_bed, nan_at):
    r = motion_bed
    rail_v = r.io.ad_range_v[0] + 4095 * r.io.ad_step_v
    other = 1 if nan_at != 1 else 2
    volts = healthy(r)["volts"]
    volts[nan_at] = math.nan
    volts[other] = rail_v
    assert check(Supervisor(r), volts=volts).code == "sensor_rail"  # elementwise: the rail is seen
    y_dot = np.zeros(6)
    y_dot[nan_at], y_dot[other] = math.nan, 0.3
    assert check(Supervisor(r), y_dot=y_dot) is None  # max |y_dot| is NaN
    pressures = healthy(r)["pressures_pa"]
    pressures[nan_at], pressures[other] = math.nan, 200e5
    assert check(Supervisor(r), pressures_pa=pressures) is None  # max chamber pressure is NaN
    pose = np.zeros(6)
    pose[3 + nan_at % 3], pose[3 + (nan_at + 1) % 3] = math.nan, 0.5
    assert check(Supervisor(r), pose_meas=pose, pose_cmd=None) is None  # max |angle| is NaN
    pose = np.zeros(6)
    pose[nan_at % 3], pose[3] = math.nan, 0.1  # translation error NaN, rotation error 0.1 rad
    f = check(Supervisor(r), pose_meas=pose)
    assert f.code == "divergence" and math.isnan(f.values["error_mm"])
    sup = Supervisor(r)
    check(sup)
    y = healthy(r)["y_m"]
    y[nan_at], y[other] = math.nan, y[other] + 0.01
    assert check(sup, y_m=y, y_cmd=None) is None  # the largest jump is NaN; so is the margin


def test_aggregates_decide_at_the_thresholds_exactly(motion_bed):
    r = motion_bed
    lim = Supervisor(r).limits
    for speed, tripped in ((lim.max_leg_speed_m_s, False), (math.nextafter(lim.max_leg_speed_m_s, 1), True)):
        for sign in (1.0, -1.0):
            y_dot = np.zeros(6)
            y_dot[2] = sign * speed
            f = check(Supervisor(r), y_dot=y_dot)
            assert (f is not None and f.code == "leg_speed" and f.values["leg"] == 3) is tripped
    m = lim.cushion_margin_m
    for y_end, tripped in ((r.legs.min_length_m + m + 1e-9, False), (r.legs.max_length_m - m + 1e-9, True)):
        y = healthy(r)["y_m"]
        y[4] = y_end
        sup = Supervisor(r)
        check(sup, y_m=y.copy(), y_cmd=y.copy())
        f = check(sup, y_m=y.copy(), y_cmd=y.copy())
        assert (f is not None and f.code == "leg_near_cushion" and f.values["leg"] == 5) is tripped


def test_a_long_hold_then_a_small_step_is_not_a_frozen_sensor(motion_bed):
    """Regression: held still for 2 s (no LVDT count changes: legit), then commanded 0.8 mm in
    two quick steps. The frozen clock starts when the command asks for travel, not when the
    channel last changed; it fires only if the leg then stays put for frozen_s."""
    sup = Supervisor(motion_bed)
    dt = 1.0 / motion_bed.loop.rate_hz
    base = healthy(motion_bed)["y_m"]
    t = 0.0
    for _ in range(2000):  # a 2 s hold at neutral
        t += dt
        assert check(sup, y_m=base.copy(), y_cmd=base.copy(), t_s=t) is None
    cmd = base + 0.0008  # a step past three LVDT steps (0.59 mm)
    frozen_cycles = int(round(motion_bed.supervisor.frozen_s / dt))
    faults = []
    for _ in range(frozen_cycles + 5):  # every leg stays put: after frozen_s, a fault
        t += dt
        faults.append(check(sup, y_m=base.copy(), y_cmd=cmd, t_s=t))
    assert all(f is None for f in faults[:frozen_cycles - 1])
    fired = [f for f in faults if f is not None]
    assert fired and fired[0].code == "sensor_frozen"
    assert fired[0].values["seconds"] == pytest.approx(motion_bed.supervisor.frozen_s, abs=2 * dt)


@pytest.mark.parametrize("amplitude_m, freq_hz", [(0.005, 1.0), (0.002, 5.0), (0.02, 0.2)])
def test_a_frozen_lvdt_under_an_oscillating_command_is_caught(motion_bed, amplitude_m, freq_hz):
    """The frozen clock pauses while the command is back near the frozen reading; it does not
    start again, so vibration about a dead channel adds up to frozen_s (review finding: with a
    reset instead of a pause, 5 mm at 1 Hz was never caught)."""
    sup = Supervisor(motion_bed)
    dt = 1.0 / motion_bed.loop.rate_hz
    base = healthy(motion_bed)["y_m"]
    fired = None
    for k in range(int(10.0 / dt)):
        cmd = base.copy()
        cmd[0] += amplitude_m * math.sin(2 * math.pi * freq_hz * k * dt)
        y = cmd.copy()
        y[0] = base[0]  # leg 1's channel is dead
        f = check(sup, y_m=y, y_cmd=cmd, t_s=k * dt)
        if f is not None:
            fired = (f, k * dt)
            break
    assert fired is not None and fired[0].code == "sensor_frozen" and fired[0].values["leg"] == 1
    assert fired[1] < 3.0  # frozen_s of asked-for travel accumulates within a few periods


# -- the duration of a move ----------------------------------------------------------------------

HEAVE_25MM = np.array([0.0, 0.0, 0.025, 0.0, 0.0, 0.0])


def test_a_move_over_one_period_is_refused_and_the_refusal_names_the_minimum(rig):
    # `move 0 0 0.025 0 0 0 --duration 0.001`: the move that put the valves on the rail.
    with pytest.raises(CommandRejected) as info:
        check_move_duration(rig, np.zeros(6), HEAVE_25MM, 0.001)
    message = str(info.value)
    assert isinstance(info.value, ValueError)
    minimum = quintic_min_duration_s(rig, np.zeros(6), HEAVE_25MM)
    travel = abs(solver_of(rig).inverse(HEAVE_25MM)[0] - solver_of(rig).inverse(np.zeros(6))[0])
    shown = re.search(r"needs at least (\d+\.\d{3}) s", message)
    assert shown is not None, message
    # the minimum rounded up to the millisecond, so that a retry with the printed value passes
    printed = float(shown.group(1))
    assert minimum <= printed < minimum + 0.001
    assert message == (
        f"move refused: 0.001 s is too short for this move: leg 1 travels {travel * 1e3:.1f} mm "
        f"and needs at least {printed:.3f} s to stay within 0.150 m/s and 3.00 m/s^2 (the "
        "minimum for this move; the speed limit sets it)")
    check_move_duration(rig, np.zeros(6), HEAVE_25MM, printed)
    check_move_duration(rig, np.zeros(6), HEAVE_25MM, minimum)  # the minimum itself passes
    # and what the retry plans passes the trajectory check at the loop rate
    traj = sample(rig, MoveProfile(np.zeros(6), HEAVE_25MM, printed))
    assert check_trajectory(rig, traj) is None


def test_move_duration_refusals_for_tiny_moves_and_bad_arguments(motion_bed):
    rig = motion_bed
    with pytest.raises(CommandRejected, match=r"^move refused: 0\.005 s is too short for this "
                       r"move: a move lasts at least 10 control periods, 0\.010 s at 1000 Hz"):
        check_move_duration(rig, np.zeros(6), [0, 0, 1e-6, 0, 0, 0], 0.005)
    check_move_duration(rig, np.zeros(6), [0, 0, 1e-6, 0, 0, 0], 0.010)
    with pytest.raises(CommandRejected, match=r"0\.0002 s is too short"):
        check_move_duration(rig, np.zeros(6), HEAVE_25MM, 0.0002)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(CommandRejected, match="positive time"):
            check_move_duration(rig, np.zeros(6), HEAVE_25MM, bad)
    with pytest.raises(CommandRejected, match="^move refused: b: a pose is six finite"):
        check_move_duration(rig, np.zeros(6), [0, 0, float("nan"), 0, 0, 0], 1.0)


def test_a_5_degree_roll_is_refused_below_its_minimum_naming_the_leg_that_sets_it(motion_bed):
    rig = motion_bed
    roll = np.array([0, 0, 0, math.radians(5), 0, 0])
    limits = quintic_move_limits(rig, np.zeros(6), roll)
    with pytest.raises(CommandRejected) as info:
        check_move_duration(rig, np.zeros(6), roll, 0.5)
    leg = limits.leg
    assert int(np.argmax(limits.travel_m)) + 1 == leg  # the leg that travels furthest
    assert (f"leg {leg} travels {limits.travel_m[leg - 1] * 1e3:.1f} mm and needs at least "
            in str(info.value))
    check_move_duration(rig, np.zeros(6), roll, limits.duration_s)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(heave=st.floats(-0.03, 0.03), roll_deg=st.floats(-5.0, 5.0), factor=st.floats(0.3, 2.0))
def test_move_duration_is_refused_exactly_below_the_minimum(motion_bed, heave, roll_deg, factor):
    b = np.array([0, 0, heave, math.radians(roll_deg), 0, 0])
    minimum = quintic_min_duration_s(motion_bed, np.zeros(6), b)
    if factor < 1.0:
        with pytest.raises(CommandRejected, match="is too short for this move"):
            check_move_duration(motion_bed, np.zeros(6), b, factor * minimum)
    else:
        assert check_move_duration(motion_bed, np.zeros(6), b, factor * minimum) is None


def test_the_readmes_table_of_faults_and_reactions_matches_the_code():
    """Every fault code with its reaction, in FAULT_CODES order, and nothing else."""
    import re

    from stewartd.runtime.supervisor import FAULT_CODES
    from tests.conftest import REPO_ROOT

    text = (REPO_ROOT / "README.md").read_text()
    rows = re.findall(r"^\| `([a-z_]+)` \| ([a-z]+) \| [^|]+ \|$", text, re.M)
    assert rows == [(code, reaction.name.lower()) for code, (reaction, _) in FAULT_CODES.items()]
