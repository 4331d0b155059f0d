"""A loop engaged on the seeded SIL motion bed running 2 s of the paper's profile, its valve
volts cycle by cycle: what the compiled-stage tests set against the numpy loop's."""

from __future__ import annotations

import numpy as np

from stewartd.rig.loader import load_rig
from stewartd.runtime.assembly import assemble
from stewartd.runtime.loop import State
from stewartd.studies.scenario import load_scenario
from tests.conftest import RIG_FILES


def engaged_run(compiled: bool, cycles: int, controller: str | None = None):
    """(assembly, the run's law, volts (cycles, 6), loop) on a fresh rig (the session's rigs'
    solvers are shared with other tests)."""
    r = load_rig(RIG_FILES["motion-bed"])
    a = assemble(r, "sil", controller=controller, seed=1, initial_pose=np.zeros(6),
                 lockstep=True, compiled=compiled)
    loop = a.loop
    while loop.state is State.OFF:
        a.step()
    loop.engage()
    while loop.state is State.ENGAGING:
        a.step()
    assert loop.state is State.ENGAGED
    sc = load_scenario("paper-angular")
    loop.run(sc.build_profile(r.trajectory.ramp_s, 2.0), redesign=True)
    law = loop.controller
    volts = np.empty((cycles, 6))
    for k in range(cycles):
        loop.cycle()
        volts[k] = loop.volts
        a.advance()
    a.close()
    return a, law, volts, loop
