"""`stewartd`'s build: the configured law with its standing design, and the transfer law
where the configured one cannot be designed over the engage path."""

from __future__ import annotations

import numpy as np
import pytest

from stewartd.cli.daemon import build
from stewartd.rig.config import parse_rig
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
    loop = build(_rig(motion_bed, law), "sil")
    assert (loop.transfer_controller.name if loop.transfer_controller else None) == transfer
    board = loop.board
    for _ in range(50):
        loop.cycle()
        board.advance(loop.dt_s)
    loop.engage()
    v_max = 0.0
    while loop.state is State.ENGAGING:
        loop.cycle()
        board.advance(loop.dt_s)
        v_max = max(v_max, float(np.abs(loop.y_dot).max()))
    assert loop.state is State.ENGAGED, loop.fault
    # the rise asks 0.036 m/s of each leg at its peak; a stable follower stays near that
    assert v_max < 0.06
    assert max(abs(x) for x in loop.pose_meas) < 0.003
    for _ in range(300):  # and the configured law holds neutral
        loop.cycle()
        board.advance(loop.dt_s)
    assert loop.state is State.ENGAGED and loop._active is loop.controller
    board.close()


def test_a_stop_on_the_way_up_stays_with_the_transfer_law(motion_bed):
    """Review finding: stopped at 60 % of the rise, robust-lyapunov took over below neutral,
    where it has no design, and ran into a chamber-pressure fault. The transfer law stays in
    charge until an engage has reached neutral."""
    loop = build(_rig(motion_bed, "robust-lyapunov"), "sil")
    board = loop.board
    for _ in range(50):
        loop.cycle()
        board.advance(loop.dt_s)
    loop.engage()
    n = int(0.6 * len(loop.trajectory))
    for _ in range(n):
        loop.cycle()
        board.advance(loop.dt_s)
    loop.stop()
    for _ in range(3000):
        loop.cycle()
        board.advance(loop.dt_s)
    assert loop.state is State.ENGAGED and loop.fault is None, loop.fault
    assert loop._active is loop.transfer_controller
    loop.park()  # and it can still go down
    while loop.state is State.PARKING:
        loop.cycle()
        board.advance(loop.dt_s)
    assert loop.state is State.STANDBY, loop.fault
    board.close()
