"""The one assembly (stewartd.runtime.assembly): the configured law with its standing design,
the transfer law where the configured one cannot be designed over the engage path, and the
one lockstep clock."""

from __future__ import annotations

import numpy as np
import pytest

from hal.base import BoardStateError
from stewartd.rig.loader import parse_rig
from stewartd.runtime.assembly import AssemblyError, assemble
from stewartd.runtime.loop import State


def _rig(motion_bed, law):
    data = motion_bed.model_dump()
    data["controller"]["name"] = law
    return parse_rig(data, law)


@pytest.mark.parametrize("law, transfer", [("robust-geometric", None), ("pd", None),
                                           ("robust-lyapunov", "pd")])
def test_every_law_engages_from_the_settled_pose(motion_bed, law, transfer):
    """robust-lyapunov needs Assumption 2, which fails between the settled pose and neutral
    (lambda_E ~1.9 on the motion bed): before the transfer law it limit-cycled on the way up
    until the leg-speed check stopped it at 0.20 m/s. Now PD carries it up, the law takes over
    engaged; a law that can be designed over the path does everything itself."""
    asm = assemble(_rig(motion_bed, law), "sil")
    loop = asm.loop
    assert (loop.transfer_controller.name if loop.transfer_controller else None) == transfer
    board = loop.board
    assert asm.lockstep and asm.period_s == loop.dt_s
    for _ in range(50):
        asm.step()
    loop.engage()
    v_max = 0.0
    while loop.state is State.ENGAGING:
        asm.step()
        v_max = max(v_max, float(np.abs(loop.y_dot).max()))
    assert loop.state is State.ENGAGED, loop.fault
    # the rise asks 0.036 m/s of each leg at its peak; a stable follower stays near that
    assert v_max < 0.06
    assert max(abs(x) for x in loop.pose_meas) < 0.003
    for _ in range(300):  # and the configured law holds neutral
        asm.step()
    assert loop.state is State.ENGAGED and loop.active_controller is loop.controller
    board.close()


def test_a_stop_on_the_way_up_stays_with_the_transfer_law(motion_bed):
    """Review finding: stopped at 60 % of the rise, robust-lyapunov took over below neutral,
    where it has no design, and ran into a chamber-pressure fault. The transfer law stays in
    charge until an engage has reached neutral."""
    asm = assemble(_rig(motion_bed, "robust-lyapunov"), "sil")
    loop = asm.loop
    board = loop.board
    assert asm.lockstep and asm.period_s == loop.dt_s
    for _ in range(50):
        asm.step()
    loop.engage()
    n = int(0.6 * len(loop.trajectory))
    for _ in range(n):
        asm.step()
    loop.stop()
    for _ in range(3000):
        asm.step()
    assert loop.state is State.ENGAGED and loop.fault is None, loop.fault
    assert loop.active_controller is loop.transfer_controller
    loop.park()  # and it can still go down
    while loop.state is State.PARKING:
        asm.step()
    assert loop.state is State.STANDBY, loop.fault
    board.close()


def test_the_transfer_reason_is_stated_and_the_simulated_rig_options_are_refused_for_hardware(
        motion_bed, monkeypatch):
    """A board on its own clock takes no plant faults or start pose, and no lockstep clock."""
    with pytest.raises(AssemblyError, match="has no device"):
        assemble(motion_bed, "sil", device="/dev/ttyUSB0")
    asm = assemble(_rig(motion_bed, "robust-lyapunov"), "sil")
    assert "Assumption 2" in asm.transfer or "lambda" in asm.transfer.lower(), asm.transfer
    asm.close()
    from hal.sil.board import SilBoard

    class OwnClock(SilBoard):  # a stand-in for a hardware board: same I/O, its own clock
        name = "own-clock"
        lockstep = False

    import hal.registry as registry

    monkeypatch.setattr(registry, "board_class", lambda name: OwnClock)
    with pytest.raises(AssemblyError, match="lockstep clock drives a simulated board only"):
        assemble(motion_bed, "own-clock", lockstep=True)
    with pytest.raises(AssemblyError, match="for the simulated rig"):
        assemble(motion_bed, "own-clock", initial_pose=np.zeros(6))
    from hal.base import Board

    with pytest.raises(BoardStateError, match="its own clock"):  # the base's, for any board
        Board.advance(OwnClock(motion_bed), 0.001)
