"""The one assembly: board, estimator, controller (with its design, and the transfer law where
the configured law needs one), supervisor, planner and loop, from a rig file and options.

The daemon (realtime and lockstep clocks) and ``stewartctl sim`` both build their loop here,
and both tick the one lockstep clock (:meth:`Assembly.advance`) when the board runs on the
simulated clock, so that what the daemon serves and what a study measures are the same loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from stewartd.control.controllers import controller_class
from stewartd.control.design import Design, compute_design
from stewartd.control.estimator import VelocityEstimator
from stewartd.control.trajectory import MoveProfile
from stewartd.runtime.loop import ControlLoop, settled_pose
from stewartd.runtime.supervisor import Supervisor

if TYPE_CHECKING:
    from hal.base import Board
    from stewartd.rig.config import RigConfig

#: ``design=STANDING``: the daemon's standing design (see :func:`standing_design`)
STANDING = "standing"


class AssemblyError(ValueError):
    """Options that do not go together (a plant fault for a hardware board, lockstep on a
    board with its own clock)."""


class _Unsupervised(Supervisor):
    """For studies of unstable settings only (``supervised=False``): setpoints are still rate
    limited, but no fault is ever raised, so a limit cycle can be measured to the end."""

    def check_cycle(self, m):
        return None


@dataclass
class Assembly:
    """What :func:`assemble` built. ``loop`` owns the board from here on."""

    rig: RigConfig
    board: Board
    loop: ControlLoop
    period_s: float
    transfer: str | None = None  #: why a transfer law moves the platform off neutral, if one does
    compiled: bool = False  #: the cycle's stages are compiled (numba), not numpy's

    @property
    def lockstep(self) -> bool:
        """The board runs on the simulated clock: :meth:`advance` moves it one period."""
        return bool(getattr(self.board, "lockstep", False))

    def advance(self) -> None:
        """The lockstep clock's tick: the simulated rig moves one period, driven by the valve
        command of the cycle just computed (on a real rig, time does this)."""
        self.board.advance(self.period_s)

    def step(self) -> None:
        """One period in lockstep: the loop's cycle, then the clock's tick."""
        self.loop.cycle()
        self.board.advance(self.period_s)

    def close(self) -> None:
        self.loop.planner.close()
        self.board.close()


def standing_design(rig: RigConfig, law: str) -> tuple[Design, bool, str]:
    """The design a daemon keeps for moves, holds, setpoints, engage and park: the inner 20 % of
    the pose limits (where Assumption 2 holds on the reference rigs; over the whole workspace it
    does not) and the path of its own engage and park between the settled pose and neutral,
    with that move's leg speed and acceleration bounds. A ``run`` gets a design of its own
    profile (``stewartd.runtime.planner``).

    Returns ``(design, needs_transfer, reason)``: where the law cannot be designed over the
    engage path (robust-lyapunov: Assumption 2 fails there, lambda_E 1.86 on the motion bed)
    the design covers the inner region only and PD must carry the platform between settled and
    neutral."""
    from stewartd.control.trajectory import sample
    from stewartd.rig.workspace import sample_reachable
    from stewartd.runtime.loop import transfer_motion

    start, neutral = settled_pose(rig), np.zeros(6)
    traj = sample(rig, MoveProfile(start, neutral, *transfer_motion(rig, start, neutral)),
                  rig.loop.rate_hz)
    v_max = float(np.linalg.norm(traj.yd_d, axis=1).max())
    a_max = float(np.linalg.norm(traj.ydd_d, axis=1).max())
    inner = np.concatenate([np.zeros((1, 6)), 0.2 * sample_reachable(rig, 300, seed=0)])
    path = traj.pose[:: max(1, len(traj) // 50)]
    design = compute_design(rig, poses=np.concatenate([inner, path]), v_max=v_max, a_max=a_max,
                            samples=300, velocity_samples=200)
    try:
        controller_class(law)(rig, design)
    except ValueError as err:
        inner_only = compute_design(rig, poses=inner, v_max=v_max, a_max=a_max, samples=300,
                                    velocity_samples=200)
        return inner_only, True, f"{err}; engage, park and fault moves use pd"
    return design, False, ""


def assemble(rig: RigConfig, backend: str = "sil", *, controller: str | None = None,
             design: Design | str | None = STANDING, seed: int = 0, faults=(), overrides=None,
             initial_pose=None, supervised: bool = True, planner=None,
             lockstep: bool = False, device: str | None = None,
             can_interface: str | None = None, compiled: bool = True) -> Assembly:
    """Build and activate the board, and build the loop around it.

    - ``controller``: a law by name (default the rig's ``controller.name``);
    - ``design``: :data:`STANDING` (the daemon's, :func:`standing_design`, with PD as the
      transfer law where the law needs one), a :class:`Design` (a study's, of its profile), or
      None (a law without bounds);
    - ``seed``, ``faults``, ``overrides``, ``initial_pose``: the simulated rig's (default start:
      hovering at the settled pose); refused for a board that is not simulated;
    - ``planner``: the planner the loop uses (default: inline, at once);
    - ``lockstep``: the board must run on the simulated clock;
    - ``device``: a hardware board's device, instead of the rig file's (``--device``);
    - ``can_interface``: the CAN board's python-can interface, instead of the rig file's
      ``board.can.interface`` (``--can-interface``);
    - ``compiled``: the cycle's stages (forward kinematics, channel map, estimator, control
      law) compiled where numba is installed (the ``fast`` extra; ``Assembly.compiled`` says
      whether they are), else numpy's, the reference (the same answers, tested; ``False``
      asks for numpy's; ``ControlLoop.use_compiled``).
    """
    from hal.registry import board_class, open_board

    cls = board_class(backend)
    simulated = bool(getattr(cls, "lockstep", False))
    if lockstep and not simulated:
        raise AssemblyError(f"the lockstep clock drives a simulated board only; {backend!r} "
                            "runs on its own clock")
    if simulated:
        if device is not None:
            raise AssemblyError(f"the {backend!r} board has no device")
        options = {"seed": seed, "faults": tuple(faults), "overrides": overrides,
                   "initial_pose": settled_pose(rig) if initial_pose is None else initial_pose}
    elif faults or overrides is not None or initial_pose is not None:
        raise AssemblyError(f"plant faults, overrides and a start pose are for the simulated rig, "
                            f"not the {backend!r} board")
    else:
        options = {} if device is None else {"device": device}
    if can_interface is not None:
        if backend != "can":
            raise AssemblyError(f"a CAN interface is for the 'can' board, not {backend!r}")
        options["interface"] = can_interface
    name = controller or rig.controller.name
    law = controller_class(name)
    transfer = None
    reason = None
    if not law.needs_design:
        design = None
    elif isinstance(design, str):
        if design != STANDING:
            raise AssemblyError(f"design {design!r}: a Design, None or {STANDING!r}")
        design, needs_transfer, why = standing_design(rig, name)
        if needs_transfer:
            transfer, reason = controller_class("pd")(rig), why
    board = open_board(backend, rig, **options)
    try:
        board.activate()
        dt = 1.0 / rig.loop.rate_hz
        sup = Supervisor(rig, dt) if supervised else _Unsupervised(rig, dt)
        loop = ControlLoop(rig, board, law(rig, design), VelocityEstimator(rig, dt), sup,
                           planner=planner, transfer_controller=transfer)
        fast = loop.use_compiled(compiled)
    except BaseException:
        board.close()
        raise
    return Assembly(rig, board, loop, dt, reason, fast)
