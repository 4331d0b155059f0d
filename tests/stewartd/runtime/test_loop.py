"""The control loop's states against the real SIL plant in lockstep."""

from __future__ import annotations

import numpy as np
import pytest

from hal.sil import Fault as PlantFault
from hal.sil.board import SilBoard
from stewartd.control.controllers import make_controller
from stewartd.rig.kinematics import solver_of
from stewartd.runtime.loop import CommandRefused, ControlLoop, State, settled_pose
from stewartd.runtime.supervisor import CommandRejected

DT = 1e-3


def make_loop(rig, initial_pose=None, faults=()):
    board = SilBoard(rig, seed=0, initial_pose=initial_pose, faults=faults)
    board.configure()
    board.activate()
    return ControlLoop(rig, board, make_controller("pd", rig)), board


def run(loop, board, seconds, record=None):
    out = []
    for _ in range(int(round(seconds / DT))):
        loop.cycle()
        board.advance(DT)
        if record:
            out.append(record(loop, board))
    return out


def engaged(rig):
    loop, board = make_loop(rig, initial_pose=np.zeros(6))
    run(loop, board, 0.05)
    loop.engage()
    run(loop, board, loop._traj.duration_s + 0.5)
    assert loop.state is State.ENGAGED, loop.fault
    return loop, board


def test_off_to_standby_then_engage_from_settled_to_neutral(motion_bed):
    settled = settled_pose(motion_bed)
    # the settled pose is just above the cushion margin on every leg
    y = solver_of(motion_bed).inverse(settled)
    np.testing.assert_allclose(y, motion_bed.legs.min_length_m + motion_bed.supervisor.cushion_margin_m + 0.005,
                               atol=1e-9)
    loop, board = make_loop(motion_bed, initial_pose=settled)
    assert loop.state is State.OFF
    with pytest.raises(CommandRefused, match="state OFF"):
        loop.engage()
    run(loop, board, 0.05)
    assert loop.state is State.STANDBY
    assert np.all(loop.volts == 0)  # valves null in STANDBY
    loop.engage()
    assert loop.state is State.ENGAGING
    duration = loop._traj.duration_s
    # 0.385 m of leg travel on all six legs, 10.2 l of oil, on a 70 l/min pump: 9.7 s at 90 %
    # of the pump's flow, plus the ramps (1 s): what the pump can deliver, and within the
    # 12 s a motion-base host allows
    h = motion_bed.hydraulics
    start = solver_of(motion_bed).inverse(loop._traj.a)  # where the platform was (near settled)
    oil = h.piston_area_m2 * float(np.abs(start - solver_of(motion_bed).inverse(np.zeros(6))).sum())
    assert duration == pytest.approx(oil / (0.9 * h.pump_flow_m3_s) + 1.0, rel=1e-9)
    assert duration <= 12.0
    rows = run(loop, board, duration + 1.0, record=lambda lp, b: (
        min((b.plant.truth.leg_lengths_m - motion_bed.legs.min_length_m).min(),
            (motion_bed.legs.max_length_m - b.plant.truth.leg_lengths_m).min()),
        b.plant.truth.supply_pa))
    assert loop.state is State.ENGAGED and loop.fault is None
    assert np.abs(board.plant.truth.pose).max() < 2e-3  # at neutral within 2 mm / 2 mrad
    margins, supply = zip(*rows)
    assert min(margins) > 0.005  # never onto the cushions
    # the pump keeps up: the supply stays within 10 % of its setting (the supervisor's
    # minimum while moving is 60 bar)
    assert min(supply) > 0.9 * h.supply_pa


def test_move_park_and_refusals(motion_bed):
    loop, board = engaged(motion_bed)
    with pytest.raises(CommandRejected, match="leg"):
        loop.move([0.3, 0.3, 0.3, 0, 0, 0], 2.0)  # out of the workspace in leg space
    assert not loop.busy
    target = np.array([0.0, 0.02, 0.04, 0.0, np.radians(2.0), 0.0])
    loop.move(target, 2.0)
    with pytest.raises(CommandRefused, match="at rest"):
        loop.move(np.zeros(6), 1.0)  # one motion at a time
    run(loop, board, 3.0)
    np.testing.assert_allclose(board.plant.truth.pose, target, atol=2e-3)
    loop.park()
    assert loop.state is State.PARKING
    run(loop, board, loop._traj.duration_s + 0.5)
    assert loop.state is State.STANDBY
    np.testing.assert_allclose(board.plant.truth.pose, loop.settled, atol=3e-3)


def test_estop_nulls_valves_and_opens_the_dump_at_once(motion_bed):
    loop, board = engaged(motion_bed)
    p0 = board.plant.truth.supply_pa
    loop.estop()
    out = loop.cycle()
    board.advance(DT)
    assert loop.state is State.ESTOP
    assert out.dump_open and np.all(out.volts == 0)
    run(loop, board, 0.5)
    assert board.plant.truth.supply_pa < 0.5 * p0
    with pytest.raises(CommandRefused, match="state ESTOP"):
        loop.engage()


def test_lvdt_break_faults_and_stops_without_cushion_impact(motion_bed):
    loop, board = make_loop(motion_bed, initial_pose=np.zeros(6),
                            faults=[PlantFault("lvdt_break", at_s=5.0, leg=3)])
    run(loop, board, 0.05)
    loop.engage()
    run(loop, board, 4.9)
    assert loop.state is State.ENGAGED
    loop.move([0.0, 0.0, 0.05, 0.0, 0.0, 0.0], 3.0)
    legs = run(loop, board, 2.0, record=lambda lp, b: b.plant.truth.leg_lengths_m.copy())
    assert loop.state is State.FAULT
    assert loop.fault.code == "sensor_rail" and loop.fault.values["leg"] == 3
    assert np.all(loop.volts == 0)  # stopped: valves at null
    legs = np.array(legs)
    assert legs.min() > motion_bed.legs.min_length_m + 0.02
    assert legs.max() < motion_bed.legs.max_length_m - 0.02
    with pytest.raises(CommandRefused, match="cause is still there"):
        loop.reset()
    assert "3" in loop.status()["faults"][0]["message"]


def test_illegal_commands_name_the_state(motion_bed):
    loop, board = make_loop(motion_bed, initial_pose=np.zeros(6))
    run(loop, board, 0.05)
    for cmd in (loop.park, loop.stop, loop.reset):
        with pytest.raises(CommandRefused, match="STANDBY"):
            cmd()
    with pytest.raises(CommandRefused, match="ENGAGED"):
        loop.move(np.zeros(6), 1.0)


def test_streamed_setpoints_are_followed_then_a_silent_host_fades_to_neutral(motion_bed):
    loop, board = engaged(motion_bed)
    timeout = motion_bed.supervisor.host_timeout_s
    # a host streams a 20 mm heave ramp at 100 Hz over 1 s, then falls silent
    for k in range(1, 101):
        loop.setpoint(np.array([0, 0, 0.02 * k / 100, 0, 0, 0]))
        run(loop, board, 0.01)
    run(loop, board, 0.3)
    assert loop.streaming and loop.state is State.ENGAGED
    assert abs(loop.pose_meas[2] - 0.02) < 0.002  # followed (tolerance: a few LVDT steps + lag)
    # silent for less than the timeout: it holds; past the timeout: a fault and the fade
    run(loop, board, timeout - 0.3 - 0.1)
    assert loop.state is State.ENGAGED
    trace = run(loop, board, 0.3, record=lambda lp, b: (lp.state, lp.pose_meas[2]))
    assert loop.state is State.FAULT and loop.fault.code == "host_timeout"
    assert not loop.streaming
    # the fade: back to neutral, smoothly, under control (valves not null), never a hold of 20 mm
    run(loop, board, loop.transfer_time_s(np.array([0, 0, 0.02, 0, 0, 0]), np.zeros(6)) + 0.5)
    assert loop.state is State.FAULT and loop._traj is None
    assert abs(loop.pose_meas[2]) < 0.002
    assert max(abs(np.diff([z for _, z in trace]))) < 0.2 * DT * 1.5  # no jump (leg speed bound)
    # reset after the fade: engaged again, holding neutral, the host no longer watched
    loop.reset()
    assert loop.state is State.ENGAGED and not loop.streaming
    run(loop, board, timeout + 0.5)
    assert loop.state is State.ENGAGED and abs(loop.pose_meas[2]) < 0.002


def test_setpoint_refusals_change_nothing(motion_bed):
    loop, board = engaged(motion_bed)
    with pytest.raises(CommandRejected, match="moves a leg"):
        loop.setpoint(np.array([0, 0, 0.05, 0, 0, 0]))  # 50 mm at once
    with pytest.raises(CommandRejected, match="pose refused"):
        loop.setpoint(np.array([0.5, 0, 0, 0, 0, 0]))  # outside the workspace
    assert not loop.streaming and np.allclose(loop.pose_cmd, 0)
    loop.move(np.array([0, 0, 0.03, 0, 0, 0]), 2.0)
    with pytest.raises(CommandRefused, match="no move or profile running"):
        loop.setpoint(np.array([0, 0, 0.001, 0, 0, 0]))
    # without a streaming host, silence is no fault: the loop holds a move's end for ever
    run(loop, board, 2.0 + motion_bed.supervisor.host_timeout_s + 0.5)
    assert loop.state is State.ENGAGED and abs(loop.pose_meas[2] - 0.03) < 0.002


def test_a_streaming_host_whose_setpoints_are_refused_is_not_silent(motion_bed):
    """The host timeout is for silence: a host that keeps streaming poses the loop refuses (too
    far from the platform, as a host ramping faster than the legs can go) is there, so the
    platform holds its last accepted command, under control, for as long as the refusals last;
    once the host falls silent the timeout runs from its last packet. Refusals before a host
    has streamed at all start no watch."""
    loop, board = engaged(motion_bed)
    timeout = motion_bed.supervisor.host_timeout_s
    loop.setpoint(np.array([0, 0, 0.005, 0, 0, 0]))
    run(loop, board, 0.5)
    far = np.array([0, 0, 0.05, 0, 0, 0])  # 45 mm from the command: refused each time
    for _ in range(int((timeout + 1.0) / 0.02)):  # 50 Hz for longer than the timeout
        assert loop.state is State.ENGAGED, loop.fault
        with pytest.raises(CommandRejected, match="moves a leg"):
            loop.setpoint(far)
        run(loop, board, 0.02)
    assert loop.state is State.ENGAGED and loop.fault is None and loop.streaming
    assert abs(loop.pose_meas[2] - 0.005) < 0.002  # held where it was accepted
    run(loop, board, timeout - 0.1)
    assert loop.state is State.ENGAGED  # silent for less than the timeout
    run(loop, board, 0.2)
    assert loop.state is State.FAULT and loop.fault.code == "host_timeout"
    # a length packet refused (outside the stroke) counts as the host's too
    loop2, board2 = engaged(motion_bed)
    loop2.setpoint_lengths(solver_of(motion_bed).inverse(np.array([0, 0, 0.005, 0, 0, 0])))
    bad = np.full(6, motion_bed.legs.max_length_m + 0.01)
    for _ in range(int((timeout + 0.5) / 0.02)):
        with pytest.raises(CommandRejected, match="stroke"):
            loop2.setpoint_lengths(bad)
        run(loop2, board2, 0.02)
    assert loop2.state is State.ENGAGED and loop2.fault is None


def test_shutting_down_in_a_hold_fault_parks(motion_bed):
    """SIGTERM in a regulating fault (here the host-timeout fade, done, holding neutral): the
    daemon parks rather than dropping the valves where the platform stands."""
    loop, board = engaged(motion_bed)
    loop.setpoint(np.array([0, 0, 0.005, 0, 0, 0]))
    run(loop, board, motion_bed.supervisor.host_timeout_s + 0.2)
    assert loop.state is State.FAULT and loop.regulating_fault
    run(loop, board, loop._traj.duration_s + 0.2 if loop._traj is not None else 0.2)
    loop.park_from_fault()
    assert loop.busy
    while loop.busy:
        run(loop, board, 0.01)
    assert loop.state is State.FAULT and not loop.regulating_fault  # parked: the valves at null
    run(loop, board, 0.05)
    assert np.all(loop.volts == 0)
    np.testing.assert_allclose(loop.y_m, solver_of(motion_bed).inverse(loop.settled), atol=0.003)
    with pytest.raises(CommandRefused):
        loop.park_from_fault()


def test_a_board_read_error_latches_board_io_and_reset_reopens_only_once_it_answers(motion_bed):
    """ros2_control's read error return: the cycle ends without a sample, the fault board_io
    stops the platform (valves at null), the loop keeps cycling, status counts the errors, and
    reset is refused while the board still fails."""
    loop, board = engaged(motion_bed)
    t0 = loop.t_s
    board.plant.schedule(PlantFault("board_read_error", at_s=t0 + 0.1, duration_s=0.3))
    run(loop, board, 0.2)
    assert loop.state is State.FAULT and loop.fault.code == "board_io", loop.fault
    assert "read failed" in loop.fault.message and "simulated link fault" in loop.fault.message
    assert np.all(loop.volts == 0.0)
    with pytest.raises(CommandRefused, match="the board still fails"):
        loop.reset()
    run(loop, board, 0.3)  # past the fault's end: the board answers again
    st = loop.status()
    # one error a cycle for 0.3 s (the tolerance: the cycles either side of the window's edges)
    assert st["board_errors"]["read"] == pytest.approx(300, abs=2)
    assert st["board_errors"]["timeouts"] == 0 and st["board_errors"]["write"] == 0
    assert [f["code"] for f in st["fault_history"]] == ["board_io"]  # one episode, once
    loop.reset()
    run(loop, board, 0.2)
    assert loop.state is State.STANDBY, loop.fault


def test_a_board_timeout_is_counted_as_one(motion_bed):
    loop, board = engaged(motion_bed)
    board.plant.schedule(PlantFault("board_timeout", at_s=loop.t_s + 0.01, duration_s=0.05))
    run(loop, board, 0.1)
    assert loop.fault.code == "board_io" and "no sample within 0.50 ms" in loop.fault.message
    assert loop.board_errors["timeouts"] == loop.board_errors["read"] > 0
    # the first late cycles were within the allowance, then the fault
    assert loop.board_errors["late"] == motion_bed.io.late_samples_allowed


def test_a_few_late_samples_repeat_the_last_command_and_latch_nothing(motion_bed):
    """A real link's jitter: a sample late for fewer cycles than io.late_samples_allowed costs
    those cycles (the last command is repeated, nothing is computed from an old sample), not
    the platform."""
    loop, board = engaged(motion_bed)
    allowed = motion_bed.io.late_samples_allowed
    board.plant.schedule(PlantFault("board_timeout", at_s=loop.t_s + 0.0101,
                                    duration_s=(allowed - 0.5) * loop.dt_s))
    before = loop.volts.copy()
    sent = []
    write = board.write
    board.write = lambda v, dump_open=False: (sent.append(np.array(v)), write(v, dump_open))
    run(loop, board, 0.05)
    assert loop.fault is None and loop.state is State.ENGAGED
    # (a window of allowed - 0.5 periods of plant time covers allowed - 2 to allowed cycles)
    assert allowed - 2 <= loop.board_errors["late"] <= allowed and loop.board_errors["read"] == 0
    assert len(sent) == 50  # a command every cycle, late ones included
    assert before.shape == sent[0].shape


def test_a_board_write_error_latches_board_io_and_the_loop_goes_on(motion_bed):
    """A write failure is a driver's (a serial or CAN board): no SIL fault makes one, so a SIL
    board that fails its writes on demand stands in for it here."""
    from hal.base import BoardIOError

    class FailingWrites(SilBoard):
        failing = False

        def _write(self, valve_v, dump_open):
            if self.failing:
                raise BoardIOError("serial: command frame not acknowledged")
            super()._write(valve_v, dump_open)

    board = FailingWrites(motion_bed, seed=0, initial_pose=np.zeros(6))
    board.configure()
    board.activate()
    loop = ControlLoop(motion_bed, board, make_controller("pd", motion_bed))
    run(loop, board, 0.05)
    board.failing = True
    run(loop, board, 0.05)
    assert loop.state is State.FAULT and loop.fault.code == "board_io"
    assert "write failed: serial: command frame not acknowledged" in loop.fault.message
    assert loop.board_errors["write"] == 50 and loop.board_errors["read"] == 0


def test_the_link_error_counts_are_the_boards_in_telemetrys_order(motion_bed):
    from stewartd.interfaces.recording import LINK_ERROR_KINDS

    loop, board = make_loop(motion_bed)
    assert loop.link_error_counts is None  # the SIL board has no link
    board.link_errors = {"crc": 3, "timeouts": 7, "bus": 1}  # what a serial or CAN board keeps
    counts = loop.link_error_counts
    assert LINK_ERROR_KINDS[0] == "crc" and LINK_ERROR_KINDS[-1] == "bus"
    assert counts.tolist() == [3, 0, 0, 0, 0, 7, 0, 1]
    board.link_errors["crc"] = 4
    assert loop.link_error_counts.tolist()[0] == 4


def test_the_loops_own_moves_follow_the_cruise_scaling_they_were_checked_with(motion_bed):
    """LiveMove.at (one float a cycle) against MoveProfile with the same ramp (arrays, what
    the standing design samples): the same poses and rates, sample for sample."""
    from stewartd.control.trajectory import MoveProfile
    from stewartd.runtime.loop import LiveMove, transfer_motion

    a, b = settled_pose(motion_bed), np.zeros(6)
    T, ramp = transfer_motion(motion_bed, a, b)
    move = LiveMove(motion_bed, a, b, T, ramp)
    move.check(motion_bed)
    prof = MoveProfile(a, b, T, ramp)
    ks = np.array([0, 1, 500, 999, 1000, 1001, 5000, len(move) - 1001, len(move) - 2, len(move) - 1])
    t = np.minimum(ks / motion_bed.loop.rate_hz, T)
    pose, rate, _ = prof._evaluate(t)
    for i, k in enumerate(ks):
        y, yd, ydd, p = move.at(int(k))
        np.testing.assert_allclose(p, pose[i], atol=1e-12)
        np.testing.assert_allclose(y, solver_of(motion_bed).inverse(pose[i]), atol=1e-12)
        np.testing.assert_allclose(yd, solver_of(motion_bed).jacobian(pose[i]) @ rate[i], atol=1e-12)
    np.testing.assert_allclose(move.at(len(move) - 1)[3], b, atol=1e-15)
    # a move whose ramps do not fit is refused
    with pytest.raises(ValueError, match="ramps"):
        LiveMove(motion_bed, a, b, 1.5, 1.0).check(motion_bed)


def _stream(loop, board, interpolate, seconds=3.0, host_hz=60.0, seed=1):
    """A host streaming roll = 1.5 deg sin(2 pi 0.5 t) at host_hz with +/-3 ms of jitter:
    the loop's commanded legs and pose each cycle, and the host's sample times."""
    rng = np.random.default_rng(seed)
    amp, f = np.radians(1.5), 0.5
    t_next, rows, sent = 0.0, [], []
    for k in range(int(seconds / DT)):
        t = k * DT
        if t >= t_next:
            pose = np.array([0, 0, 0, amp * np.sin(2 * np.pi * f * t), 0, 0])
            loop.setpoint(pose, interpolate=interpolate)
            sent.append(t)
            t_next += 1.0 / host_hz + rng.uniform(-0.003, 0.003)
        loop.cycle()
        board.advance(DT)
        rows.append((t, loop.y_setpoint.copy(), loop.pose_cmd[3]))
    return rows, amp, f


def test_an_interpolated_host_stream_has_no_steps_and_one_period_of_latency(motion_bed):
    loop, board = engaged(motion_bed)
    rows, amp, f = _stream(loop, board, interpolate=True)
    assert loop.state is State.ENGAGED and loop.fault is None
    t = np.array([r[0] for r in rows])
    y = np.array([r[1] for r in rows])
    roll = np.array([r[2] for r in rows])
    steady = t > 0.5
    # no steps: the legs' command moves by at most what the signal's own leg speed allows in
    # one cycle (peak roll rate 2 pi f amp through J at neutral), with 50 % for the jitter
    # (a sample 3 ms early makes one line 20 % steeper) and the line's corners
    J = solver_of(motion_bed).jacobian(np.zeros(6))
    peak_leg_speed = float(np.abs(J[:, 3]).max()) * 2 * np.pi * f * amp
    steps = np.abs(np.diff(y[steady], axis=0)).max()
    assert steps <= 1.5 * peak_leg_speed * DT, (steps, peak_leg_speed * DT)
    # latency: the commanded roll is the host's signal delayed by one host period (16.7 ms,
    # the running mean of the jittered spacing): the best-fitting delay of a sine
    delays = np.arange(0.0, 0.04, 0.0005)
    err = [np.abs(roll[steady] - amp * np.sin(2 * np.pi * f * (t[steady] - d))).max() for d in delays]
    best = delays[int(np.argmin(err))]
    assert abs(best - 1 / 60) < 0.0035, best
    assert abs(loop.host_period_s - 1 / 60) < 0.002
    # without interpolation the command steps at each sample (the supervisor's rate limit
    # turns the step into a ramp of max_leg_speed, far steeper than the signal)
    loop2, board2 = engaged(motion_bed)
    rows2, _, _ = _stream(loop2, board2, interpolate=False)
    y2 = np.array([r[1] for r in rows2])
    raw = np.abs(np.diff(y2[steady], axis=0)).max()
    assert raw == pytest.approx(motion_bed.workspace.max_leg_speed_m_s * DT, rel=1e-6)
    assert raw > 1.5 * steps, steps  # the raw stream steps at the rate limit, twice the signal


def test_a_hosts_jump_is_a_line_within_the_leg_speed_and_acceleration_that_the_law_follows():
    """A host that jumps 1 deg in roll at once (as MCIS's start ramp does, a sample a tick) and
    holds it at 60 Hz: the interpolated command becomes one straight line in leg space whose
    longest leg speeds up at the workspace's leg acceleration (3 m/s^2) to its leg speed
    (0.15 m/s) and slows down to rest on the target, the host's repeated samples leaving it
    under way. Hand calculation: a trapezoid, D / v + v / a. The hydraulic-aware law follows
    it without a fault (measured: true peak 0.168 m/s; a 16.7 ms line with its velocity
    clipped tripped leg_speed here at 0.2003 m/s, a line at full speed from rest peaked at
    0.202 and tripped it on a plant with 30 % less bulk modulus)."""
    from stewartd.rig.loader import load_rig
    from stewartd.runtime.assembly import assemble
    from tests.conftest import RIG_FILES

    rig = load_rig(RIG_FILES["motion-bed"])
    asm = assemble(rig, "sil", controller="hydraulic-aware", seed=0, initial_pose=np.zeros(6),
                   lockstep=True)
    loop = asm.loop
    try:
        while loop.state is not State.ENGAGED or loop.busy:
            if loop.state is State.STANDBY and not loop.busy:
                loop.engage()
            asm.step()
        target = np.array([0.0, 0.0, 0.0, np.radians(1.0), 0.0, 0.0])
        y_to = solver_of(rig).inverse(target)
        y_from = loop.y_setpoint.copy()
        v, a = rig.workspace.max_leg_speed_m_s, rig.workspace.max_leg_accel_m_s2
        d = float(np.abs(y_to - y_from).max())
        assert d > v * v / a  # long enough to reach the leg speed: a trapezoid
        needs_s = d / v + v / a
        ys, peak = [], 0.0
        for tick in range(60):
            loop.setpoint(target, interpolate=True)
            for _ in range(17 if tick % 3 else 16):  # 60 Hz on the 1 kHz loop
                asm.step()
                ys.append(loop.y_setpoint.copy())
                peak = max(peak, float(np.abs(asm.board.truth.leg_velocities_m_s).max()))
                assert loop.fault is None, loop.fault
        ys = np.array(ys)
        # within the leg speed, and the acceleration (second differences; 1e-9: rounding)
        assert np.abs(np.diff(ys, axis=0)).max() <= v * DT * (1 + 1e-9)
        assert np.abs(np.diff(ys, 2, axis=0)).max() <= a * DT * DT * (1 + 1e-6)
        # one straight line: every leg's share of the move is the same at every cycle
        share = (ys - y_from) / (y_to - y_from)
        assert np.ptp(share, axis=1).max() < 1e-9
        arrived = int(np.argmax(np.all(np.abs(ys - y_to) < 1e-12, axis=1)))
        assert abs((arrived + 1) * DT - needs_s) < 2 * DT, (arrived, needs_s)
        np.testing.assert_allclose(asm.board.truth.leg_lengths_m, y_to, atol=1e-3)
        assert loop.state is State.ENGAGED
        # the legs' true speed stays well inside the supervisor's 0.20 m/s (0.168 measured)
        assert peak < 0.19, peak
    finally:
        asm.close()


def test_a_length_setpoint_is_followed_as_the_pose_it_gives(motion_bed):
    loop, board = engaged(motion_bed)
    target = np.array([0.0, 0.0, 0.01, np.radians(0.5), 0.0, 0.0])
    lengths = solver_of(motion_bed).inverse(target)
    loop.setpoint_lengths(lengths)
    np.testing.assert_allclose(loop.pose_cmd, target, atol=1e-9)  # the FK of the lengths
    run(loop, board, 1.0)
    np.testing.assert_allclose(board.plant.truth.leg_lengths_m, lengths, atol=1.5e-3)
    far = lengths.copy()
    far[2] = motion_bed.legs.max_length_m + 0.01
    with pytest.raises(CommandRejected, match="stroke"):
        loop.setpoint_lengths(far)
    with pytest.raises(CommandRejected, match="finite"):
        loop.setpoint_lengths([1.5, 1.5, float("nan"), 1.5, 1.5, 1.5])
    np.testing.assert_allclose(loop.pose_cmd, target, atol=1e-9)  # refused: nothing changed


def test_the_missed_streak_a_resets_wait_for_the_board_leaves_is_not_a_deadline_streak(motion_bed):
    """A reset after board_io waits for the reopened board (up to board.reopen_timeout_s, in
    the daemon's slack): the periods it took come to the next cycle as a missed streak. That
    streak is the reset's, not the machine's: it latches no deadline_streak; cycles late after
    it count on from there, and once a cycle is on time a new streak counts whole."""
    limit = motion_bed.supervisor.deadline_streak
    loop, board = make_loop(motion_bed, initial_pose=np.zeros(6))
    run(loop, board, 0.05)
    assert loop.state is State.STANDBY, loop.fault
    board.plant.schedule(PlantFault("board_read_error", at_s=loop.t_s + 0.01, duration_s=0.02))
    run(loop, board, 0.05)
    assert loop.fault.code == "board_io", loop.fault
    loop.reset()
    streak = 10 * limit  # a reset that held the loop for ten times the limit

    def cycles(streaks):
        for s in streaks:
            loop.cycle(missed_streak=s)
            board.advance(DT)

    cycles([streak, streak + 1, streak + limit])  # the reset's, then late cycles within the limit
    assert loop.fault is None and loop.state in (State.OFF, State.STANDBY), loop.fault
    cycles([streak + limit + 1])  # late cycles past the limit after it: counted
    assert loop.fault is not None and loop.fault.code == "deadline_streak", loop.fault
    # the excuse ends with the first cycle on time: a later streak counts whole
    loop2, board2 = make_loop(motion_bed, initial_pose=np.zeros(6))
    run(loop2, board2, 0.05)
    board2.plant.schedule(PlantFault("board_read_error", at_s=loop2.t_s + 0.01, duration_s=0.02))
    run(loop2, board2, 0.05)
    loop2.reset()
    for s in (streak, 0, limit + 1):
        loop2.cycle(missed_streak=s)
        board2.advance(DT)
    assert loop2.fault is not None and loop2.fault.code == "deadline_streak", loop2.fault


def test_the_supervisor_reads_one_record_whose_arrays_are_the_loops_buffers(motion_bed):
    """No allocation for the supervisor's input: every cycle hands it the same record, whose
    arrays are the loop's own buffers (filled in place), in OFF, STANDBY and ENGAGING alike."""
    loop, board = make_loop(motion_bed)
    seen = []
    check = loop.supervisor.check_cycle

    def spy(m):
        seen.append((m, m.y_m, m.y_dot, m.pressures_pa, m.pose_meas, m.pose_cmd, m.moving,
                     m.y_cmd is None))
        return check(m)

    loop.supervisor.check_cycle = spy
    run(loop, board, 0.05)
    loop.engage()
    run(loop, board, 0.1)
    assert loop.state is State.ENGAGING and loop.fault is None
    buffers = (loop.y_m, loop.y_dot, loop.pressures_pa, loop.pose_meas, loop.pose_cmd)
    record = seen[0][0]
    assert all(s[0] is record and all(a is b for a, b in zip(s[1:6], buffers)) for s in seen)
    # not moving (OFF, STANDBY: no setpoint) at first, then moving under control
    assert seen[0][6:] == (False, True) and seen[-1][6:] == (True, False)
