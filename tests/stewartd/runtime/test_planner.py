"""Planning off the loop's thread: the planning process gives the same plans as the inline
planner (it runs the same code on the same rig text), refusals come back as answers, and the
loop holds while it waits."""

from __future__ import annotations

import os

import numpy as np
import pytest

from stewartd.control.trajectory import MoveProfile
from stewartd.runtime.loop import State
from stewartd.runtime.planner import InlinePlanner, ProcessPlanner
from stewartd.runtime.shm import shm_dir
from tests.conftest import REPO_ROOT
from tests.stewartd.runtime.test_loop import make_loop, run

CONFIG = REPO_ROOT / "config" / "motion-bed.toml"


@pytest.fixture(scope="module")
def process_planner():
    planner = ProcessPlanner(CONFIG.read_text(), str(CONFIG))
    yield planner
    planner.close()


def test_the_process_plans_exactly_what_the_inline_planner_plans(motion_bed, process_planner):
    inline = InlinePlanner(motion_bed)
    move = MoveProfile(np.zeros(6), np.array([0.02, 0, 0.05, 0, 0.05, 0]), 2.0)
    a = inline.poll() if inline.submit(move) else None
    ticket = process_planner.submit(move)
    b = process_planner.wait(60)
    assert b.ticket == ticket and b.error is None and a.error is None
    for name in ("t_s", "pose", "pose_rate", "pose_accel", "y_d", "yd_d", "ydd_d"):
        np.testing.assert_array_equal(getattr(a.traj, name), getattr(b.traj, name))
    # a robust law's design for the profile comes with it, the same as designed here
    process_planner.submit(move, "robust-geometric")
    c = process_planner.wait(60)
    inline.submit(move, "robust-geometric")
    d = inline.poll()
    assert c.design.summary() == d.design.summary()


def test_refusals_come_back_as_answers(process_planner):
    far = MoveProfile(np.zeros(6), np.array([0.5, 0, 0, 0, 0, 0]), 20.0)
    ticket = process_planner.submit(far)
    r = process_planner.wait(60)
    assert r.ticket == ticket and r.traj is None and "surge" in r.error
    assert process_planner.poll() is None  # nothing else pending, and it does not block


def engaged_with(motion_bed, planner):
    """Engaged at neutral and at rest; the engage itself needs no planner (a LiveMove)."""
    loop, board = make_loop(motion_bed, initial_pose=np.zeros(6))
    loop.planner = planner
    run(loop, board, 0.05)
    assert loop.state is State.STANDBY
    assert loop.engage() is None and loop.trajectory is not None  # followed at once
    while loop.state is State.ENGAGING:
        run(loop, board, 0.01)
    assert loop.state is State.ENGAGED and loop.fault is None
    run(loop, board, 0.5)
    return loop, board


def test_the_loop_holds_while_the_process_plans(motion_bed, process_planner):
    loop, board = engaged_with(motion_bed, process_planner)
    y0 = loop.y_m.copy()
    ticket = loop.move(np.array([0, 0, 0.01, 0, 0, 0]), 1.0)
    assert ticket is not None and loop.busy and loop.trajectory is None
    # a few cycles while the answer is on its way: the platform is held (under control)
    for _ in range(30):
        run(loop, board, 0.001)
        if loop.trajectory is not None:
            break
    assert np.abs(loop.y_m - y0).max() < 0.001
    while loop.trajectory is None:  # lockstep here: wait for the answer as long as it takes
        r = loop.planner.wait(60)
        loop._take_plan(r)
    assert loop.fault is None, loop.fault
    assert loop.plans_done and loop.plans_done[-1][:2] == (ticket, True)
    # a second move while one runs is refused at once (not at rest)
    from stewartd.runtime.loop import CommandRefused

    with pytest.raises(CommandRefused):
        loop.move(np.array([0, 0, 0.02, 0, 0, 0]), 1.0)
    # stop cancels: a late answer to a cancelled plan is ignored
    loop.stop()
    assert not loop.busy and loop.state is State.ENGAGED


def test_run_summaries_are_made_by_the_process(process_planner):
    """The end of a run: the record in shared memory, summarised in the planning process, with
    the amplitude error and lag of a hand-made response (0.9 x the command, 10 deg late)."""
    import os

    from stewartd.runtime.planner import run_record

    n = 20001
    path, rec = run_record(n)
    table = rec.array
    t = np.arange(n) * 1e-3
    w = 2 * np.pi * 0.2
    table[:, 0] = t
    table[:, 1:13] = 0.0
    table[:, 4] = 0.05 * np.sin(w * t)  # roll command (rad)
    table[:, 10] = 0.9 * 0.05 * np.sin(w * t - np.radians(10))
    del table
    rec.close()  # the daemon closes its mapping before it asks
    ticket = process_planner.summarise(path, n, "hand", {"roll": [0.2]}, 20.0, True)
    got = None
    for _ in range(600):
        got = process_planner.poll_summary()
        if got is not None:
            break
        process_planner._drain(0.1)
    assert got is not None and got[0] == ticket
    roll = got[1]["axes"]["roll"]
    assert abs(roll["amplitude_error"][0] - 0.1) < 1e-6 and abs(roll["phase_lag_deg"][0] - 10) < 1e-6
    assert not os.path.exists(path)  # the record is removed once summarised


class _NextPollPlanner(InlinePlanner):
    """Answers on the next poll, like the planning process (a stand-in: deterministic)."""

    inline = False


def test_a_cancelled_plan_is_answered_and_a_late_answer_ignored(motion_bed):
    loop, board = make_loop(motion_bed, initial_pose=np.zeros(6))
    run(loop, board, 0.05)
    loop.planner = _NextPollPlanner(motion_bed)
    ticket = loop.engage()
    run(loop, board, 0.002)
    while loop.busy:
        run(loop, board, 0.001)
    assert loop.state is State.ENGAGED
    loop.plans_done.clear()
    ticket = loop.move(np.array([0, 0, 0.02, 0, 0, 0]), 1.0)
    loop.stop()  # before its plan came back
    assert loop.plans_done == [(ticket, False, "cancelled: stopped", 0, 0.0, None)]
    run(loop, board, 0.01)  # the late answer: ignored, nothing moves
    assert not loop.busy and loop.trajectory is None and loop.state is State.ENGAGED


def test_a_dead_planning_process_is_replaced_by_inline_planning(motion_bed):
    """A planner that died (killed, out of memory) must not leave the platform unable to
    park (parking never asks it) nor unable to move: the loop plans inline from then on and
    says so."""
    planner = ProcessPlanner(CONFIG.read_text(), str(CONFIG))
    try:
        loop, board = engaged_with(motion_bed, planner)
        planner._proc.kill()
        planner._proc.join(10)
        assert loop.move(np.array([0, 0, 0.01, 0, 0, 0]), 1.0) is None  # planned here
        assert loop.planner_lost and isinstance(loop.planner, InlinePlanner)
        assert loop.trajectory is not None
        run(loop, board, 1.5)
        assert loop.state is State.ENGAGED and not loop.busy and loop.fault is None
        loop.park()
        run(loop, board, 0.01)
        assert loop.state is State.PARKING and loop.trajectory is not None
    finally:
        planner.close()


def test_parking_needs_no_planner_even_a_wedged_one(motion_bed):
    """Review finding: a planning process wedged on a FIFO left park refused ("planning took
    longer than 30 s"). The loop's own moves (engage, park, a fault's fade or park) are
    followed live and never wait for the planner."""

    class Wedged:  # a planner that takes requests and never answers
        inline = False

        def submit(self, *args):
            return 1

        def poll(self):
            return None

        def close(self):
            pass

    loop, board = make_loop(motion_bed, initial_pose=np.zeros(6))
    loop.planner = Wedged()
    run(loop, board, 0.05)
    loop.engage()
    while loop.state is State.ENGAGING:
        run(loop, board, 0.01)
    assert loop.state is State.ENGAGED
    assert loop.move(np.array([0, 0, 0.02, 0, 0, 0]), 2.0) == 1  # waits for the wedged planner
    run(loop, board, 0.1)
    assert loop.busy and loop.trajectory is None
    loop.stop()  # the stuck request is cancelled
    loop.park()
    assert loop.trajectory is not None and loop.state is State.PARKING
    while loop.state is State.PARKING:
        run(loop, board, 0.05)
    assert loop.state is State.STANDBY and loop.fault is None


def test_a_csv_run_is_read_and_planned_in_the_process(motion_bed, process_planner, tmp_path):
    """Review finding: the CSV of a run was read in the daemon's handler (0.2 s for 10 min of
    rows, in the loop's thread). A ProfileRecipe is built where it is planned; a bad file comes
    back as the plan's refusal, naming the line."""
    import tomllib

    from stewartd.runtime.planner import ProfileRecipe
    from stewartd.studies.scenario import parse_scenario

    t = np.arange(0, 12.001, 0.01)
    rows = [f"{x:.3f},{0.02 * np.sin(2 * np.pi * 0.5 * x) * min(1, x / 2, (12 - x) / 2):.6f}" for x in t]
    good = tmp_path / "heave.csv"
    good.write_text("time_s,heave_m\n" + "\n".join(rows) + "\n")
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,heave_m\n0,0\n0.1,abc\n")
    for path, expect in ((good, None), (bad, "bad.csv:3: heave_m"), (tmp_path / "missing.csv", "cannot read")):
        sc = parse_scenario(tomllib.loads(f'duration_s = 12.0\n[profile]\ncsv = "{path}"\n'),
                            "<test>", "test")
        process_planner.submit(ProfileRecipe(sc, 2.0, 12.0, (0.0,) * 6))
        r = process_planner.wait(60)
        if expect is None:
            assert r.error is None and abs(r.traj.pose[:, 2]).max() > 0.015
        else:
            assert r.traj is None and expect in r.error, r.error


def test_the_planning_process_removes_its_plan_files_when_it_ends(motion_bed):
    """A plan the daemon still holds when it exits (mapped, or answered and never taken) is
    not handed back through the releaser: the planning process removes every plan file of its
    own at its end (before, they stayed in /dev/shm until the next start's stale-file sweep)."""
    planner = ProcessPlanner(CONFIG.read_text(), str(CONFIG))
    try:
        move = MoveProfile(np.zeros(6), np.array([0, 0, 0.02, 0, 0, 0]), 1.0)
        planner.submit(move)
        held = planner.wait(60)  # mapped here, still held
        assert held.error is None
        planner.submit(move)
        planner._drain(60)  # answered, never taken
        paths = [p for _t, p, *_ in planner._plans]
        child = planner._proc.pid
        mine = [n for n in os.listdir(shm_dir()) if n.startswith(f"stewartd-{child}-plan-")]
        assert len(mine) == 2 and len(paths) == 1
    finally:
        planner.close()
    assert [n for n in os.listdir(shm_dir()) if n.startswith(f"stewartd-{child}-plan-")] == []
    assert held.traj.y_d.shape[1] == 6  # the mapping itself stays valid (the name alone went)
