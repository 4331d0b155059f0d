"""Planning a motion segment: sample a profile at the loop rate, check it, and (for a profile a
robust law will follow) design the controller's bounds for it, off the control loop's thread.

Sampling and checking cost tens to hundreds of milliseconds (docs/benchmarks.md, "The daemon's
planning and moves"): done inside a 1 kHz cycle that is a streak of missed deadlines, a
fault by itself. So the daemon plans in a child process (:class:`ProcessPlanner`), started
before the loop, at normal priority, on whatever core is free: the loop submits a request and
polls for the answer in later cycles, holding where it is meanwhile. The result travels as one
``.npy`` file in shared memory (``/dev/shm``), mapped by the loop (no copy, no pickling of
megabytes); the design (a few small arrays) is pickled on the pipe. When the loop drops the
plan (it finished, was replaced, or a stop, fault, reset or estop cut it short) the daemon's
:class:`~stewartd.runtime.shm.Releaser` unmaps it a piece a cycle in the slack and hands the
file back, and this process unlinks it (freeing its pages here, not in the loop); at its own
end (the daemon's exit, or death) it removes every plan file of its own still there.

:class:`InlinePlanner` plans at once in the caller's thread: for ``stewartctl sim``, the tests
and the daemon's lockstep clock, where nothing waits on a deadline and the same cycle must give
the same result every time.

Both run the same :func:`plan_segment` (and :func:`stewartd.control.design.design_for`), so a plan does
not depend on where it was made.

The same process computes the tracking summary at the end of a ``run`` (fits of sines over tens
of thousands of samples: 30-40 ms): the daemon records the run into a file in shared memory
(:func:`run_record`) and asks for its summary (:meth:`ProcessPlanner.summarise`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from stewartd.control.trajectory import (
    LegTrajectory,
    MoveProfile,
    Profile,
    check_trajectory,
    sample,
)
from stewartd.errors import StewartdError
from stewartd.rig.kinematics import solver_of
from stewartd.runtime import shm

if TYPE_CHECKING:
    from stewartd.control.design import Design
    from stewartd.rig.config import RigConfig
    from stewartd.studies.scenario import Scenario

_FIELDS = ("t_s", "pose", "pose_rate", "pose_accel", "y_d", "yd_d", "ydd_d")
_WIDTH = 1 + 6 * 6


class PlanRefused(StewartdError, ValueError):
    """A segment that may not be followed (it leaves the workspace, a leg would go too fast, a
    robust law's assumptions fail on it); the message says which and where."""


def run_record(n: int):
    """A run's record (t, pose_cmd, pose_meas: ``(n, 13)``) in shared memory, for the daemon to
    fill a row a cycle and the planning process to summarise. Creating it maps a sparse file
    and touches nothing (no megabytes allocated in a cycle); returns ``(path, MappedArray)``
    (the table is its ``array``; release it with a :class:`stewartd.runtime.shm.Releaser`)."""
    rec = shm.MappedArray.create(shm.new_path("run"), (n, 13))
    return rec.path, rec


def summarise_record(path: str, k: int, name: str, excited_axes: dict, end_s: float,
                     completed: bool) -> dict:
    from stewartd.studies.metrics import run_tracking_summary

    table = np.load(path, mmap_mode="r")
    try:
        return run_tracking_summary(name, excited_axes, table[:k, 0], table[:k, 1:7], table[:k, 7:13],
                                    end_s, completed)
    finally:
        del table
        try:
            os.unlink(path)
        except OSError:
            pass


@dataclass(frozen=True)
class ProfileRecipe:
    """A ``run`` request's scenario, parsed and built where it is planned: a scenario TOML is
    parsed and validated there (a large or deeply nested one costs milliseconds, or raises
    RecursionError, in the loop's thread), and a CSV of minutes of motion takes hundreds of
    milliseconds to read. The profile must start at ``start_pose`` (the commanded pose when the
    run was asked for).

    ``scenario`` is a built-in name or the text of a scenario TOML; ``uploads`` pairs the name a
    scenario's ``profile.csv`` gives with the daemon's own spool file of that ``upload`` (the
    daemon never opens a path a client names); ``duration_s`` None means the scenario's;
    a scenario written for another rig is refused (``scenario.check_rig``). The spool files are removed once
    read (here, off the loop: a file of megabytes takes a while to free)."""

    #: a run request's text, one the front-end spooled, or a parsed Scenario (stewartctl sim,
    #: tests)
    scenario: str | SpooledText | Scenario
    ramp_s: float
    duration_s: float | None
    start_pose: tuple
    uploads: tuple = ()

    def build(self, rig: RigConfig) -> tuple[Profile, dict]:
        """The profile and what the daemon needs of the scenario (``name``, ``excited_axes``,
        ``duration_s``). Raises ``ValueError`` (ScenarioError, TrajectoryError, PlanRefused)
        naming the key, line or field."""
        from stewartd.control.trajectory import TrajectoryError
        from stewartd.studies.scenario import ScenarioError, check_rig, scenario_from_request

        text = self.scenario.read() if isinstance(self.scenario, SpooledText) else self.scenario
        try:
            sc = scenario_from_request(text) if isinstance(text, str) else text
            check_rig(sc, rig)
            duration = sc.duration_s if self.duration_s is None else self.duration_s
            files = dict(self.uploads)
            if isinstance(text, str) and sc.profile.csv is not None:
                if sc.profile.csv not in files:
                    raise ScenarioError(
                        f"{sc.source}: profile.csv: {sc.profile.csv[:80]!r} was not uploaded with "
                        "the request (the daemon opens no file a client names: `stewartctl run "
                        "FILE.toml` uploads the CSV the scenario names)")
                try:
                    profile = sc.build_profile(self.ramp_s, duration, files=files)
                except TrajectoryError as err:  # name the client's file, not the spool file
                    raise TrajectoryError(str(err).replace(files[sc.profile.csv],
                                                           sc.profile.csv[:80])) from None
            else:
                profile = sc.build_profile(self.ramp_s, duration)
        finally:
            for _name, path in self.uploads:
                try:
                    os.unlink(path)
                except OSError:
                    pass
        return profile, {"name": sc.name, "excited_axes": sc.excited_axes(), "duration_s": duration}


@dataclass(frozen=True)
class SpooledText:
    """A ``run`` request's scenario text in a spool file of the front-end process's (so that
    the loop hands the planner a path, not 48 KB to pickle): read, bounded, and removed where
    the plan is made."""

    path: str

    def read(self) -> str:
        from stewartd.interfaces.messages import MAX_SCENARIO_BYTES

        try:
            with open(self.path, "rb") as f:
                data = f.read(MAX_SCENARIO_BYTES + 1)
        finally:
            try:
                os.unlink(self.path)
            except OSError:
                pass
        return data[:MAX_SCENARIO_BYTES].decode("utf-8", "replace")


@dataclass(frozen=True)
class PlanResult:
    ticket: int
    traj: LegTrajectory | None
    design: Design | None
    error: str | None
    info: dict | None = None  #: a run's scenario: name, excited_axes, duration_s


def plan_segment(rig: RigConfig, profile) -> tuple[LegTrajectory, dict | None]:
    """Sample an operator's motion at the loop rate and check it in full (a move's minimum
    duration, :func:`check_trajectory`: workspace with margin, axis limits, leg speed and
    acceleration); for a :class:`ProfileRecipe`, also what it says of its scenario (else
    None). The loop's own engage, park and fade are never planned here (``loop.LiveMove``
    checks them). Raises :class:`PlanRefused`."""
    info = None
    if isinstance(profile, ProfileRecipe):
        recipe = profile
        try:
            profile, info = recipe.build(rig)
        except OSError as err:
            raise PlanRefused(f"cannot read the profile: {err.strerror or err}") from None
        except RecursionError:
            raise PlanRefused("the scenario nests too deeply") from None
        start = profile.evaluate(np.array([0.0]))[0][0]
        if np.abs(start - np.asarray(recipe.start_pose)).max() > 1e-6:
            raise PlanRefused("the profile must start at the commanded pose (neutral)")

    if isinstance(profile, MoveProfile):
        # the continuous quintic, whatever its duration: a move of one period sampled at the
        # loop rate has zero rate at both of its samples (check_trajectory's differences catch
        # it too; this says the minimum duration)
        from stewartd.runtime.supervisor import CommandRejected, check_move_duration

        try:
            check_move_duration(rig, profile.a, profile.b, profile.duration_s)
        except CommandRejected as err:
            raise PlanRefused(str(err)) from None
    traj = sample(rig, profile, rig.loop.rate_hz)
    try:
        check_trajectory(rig, traj)
    except ValueError as err:
        raise PlanRefused(str(err)) from None
    return traj, info


def design_segment(rig: RigConfig, traj: LegTrajectory, controller_name: str) -> Design:
    """The robust law's bounds over the poses, speeds and accelerations of ``traj`` (what
    ``stewartctl sim`` designs for the same profile); refused when the law cannot use them."""
    from stewartd.control.controllers import controller_class
    from stewartd.control.design import design_for

    design = design_for(rig, traj)
    try:
        controller_class(controller_name)(rig, design)  # the law's own checks (Assumption 2)
    except ValueError as err:
        raise PlanRefused(f"{controller_name} cannot follow this profile: {err}") from None
    return design


def _plan(rig, profile, controller_name
          ) -> tuple[LegTrajectory | None, Design | None, str | None, dict | None]:
    """Plan a request; every failure is an answer (traj None, error): the words of a refusal,
    or for anything unexpected its type only (the details are not for the client)."""
    try:
        traj, info = plan_segment(rig, profile)
        design = design_segment(rig, traj, controller_name) if controller_name else None
        return traj, design, None, info
    except (ValueError, ArithmeticError) as err:
        return None, None, str(err), None
    except RecursionError:
        return None, None, "the request nests too deeply", None
    except Exception as err:  # noqa: BLE001 (MemoryError, a bug: still an answer)
        return None, None, f"cannot plan this request ({type(err).__name__})", None


class InlinePlanner:
    """Plans at once, in the caller's thread; :meth:`poll` gives the answer on the next call."""

    inline = True

    def __init__(self, rig: RigConfig):
        self.rig = rig
        self._next = 1
        self._done: list[PlanResult] = []
        self._summaries: list[tuple[int, dict]] = []

    def summarise(self, path: str, k: int, name: str, excited_axes: dict, end_s: float,
                  completed: bool) -> int:
        ticket = self._next
        self._next += 1
        self._summaries.append((ticket, summarise_record(path, k, name, excited_axes, end_s, completed)))
        return ticket

    def poll_summary(self) -> tuple[int, dict] | None:
        return self._summaries.pop(0) if self._summaries else None

    def submit(self, profile: Profile | ProfileRecipe, design_for: str | None = None) -> int:
        ticket = self._next
        self._next += 1
        traj, design, error, info = _plan(self.rig, profile, design_for)
        self._done.append(PlanResult(ticket, traj, design, error, info))
        return ticket

    def discard(self, paths) -> None:
        """Remove files the loop no longer needs (uploads nobody ran)."""
        _unlink_all(paths)

    def poll(self) -> PlanResult | None:
        return self._done.pop(0) if self._done else None

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------------------------
# The planning process


_shm_dir = shm.shm_dir


def _worker(conn, config_text: str, source: str) -> None:  # pragma: no cover (runs in the child)
    import signal
    import tomllib

    from stewartd.rig.loader import parse_rig

    # a Ctrl-C, a terminal's SIGHUP or any signal to the process group is for the daemon,
    # which decides (it parks, then closes this process; the daemon's module docstring,
    # "Signals"); this process must still be there to plan what the daemon asks meanwhile
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGQUIT, signal.SIGHUP,
                   signal.SIGUSR1, signal.SIGUSR2):
        signal.signal(signum, signal.SIG_IGN)
    try:
        os.nice(10)  # below everything interactive; the loop is SCHED_FIFO anyway
    except OSError:
        pass
    rig = parse_rig(tomllib.loads(config_text), source)
    if rig.loop.cpu is not None:  # keep off the loop's core when it has one of its own
        try:
            os.sched_setaffinity(0, os.sched_getaffinity(0) - {rig.loop.cpu} or os.sched_getaffinity(0))
        except OSError:
            pass
    solver_of(rig)  # noqa: B018 (build the cached solver before the first request)
    made: set[str] = set()  # this process's plan files the daemon has not handed back yet
    try:
        _serve(conn, rig, made)
    finally:  # the daemon's exit (or death): every plan file of ours goes, mapped or not
        _unlink_all(made)


def _serve(conn, rig, made: set[str]) -> None:  # pragma: no cover (runs in the child)
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return  # the daemon is gone
        if request is None:
            return
        if request[0] == "summary":
            _, ticket, args = request
            try:
                conn.send(("summary", ticket, summarise_record(*args)))
            except Exception as err:  # noqa: BLE001 (the daemon must get an answer)
                conn.send(("summary", ticket, {"note": f"no summary: {type(err).__name__}: {err}"}))
            continue
        if request[0] == "discard":
            _unlink_all(request[1])
            made.difference_update(request[1])
            continue
        _, ticket, profile, controller_name = request
        path = None
        info = None
        try:
            traj, design, error, info = _plan(rig, profile, controller_name)
            if traj is not None:
                table = np.empty((len(traj), _WIDTH))
                table[:, 0] = traj.t_s
                for j, name in enumerate(_FIELDS[1:]):
                    table[:, 1 + 6 * j:7 + 6 * j] = getattr(traj, name)
                path = shm.new_path("plan")  # this process's pid: stale once it is gone
                made.add(path)
                with open(path, "wb") as fh:
                    np.save(fh, table)
        except Exception as err:  # noqa: BLE001 (out of memory, a full /dev/shm: an answer, not a death)
            if path is not None:
                made.discard(path)
                try:
                    os.unlink(path)
                except OSError:
                    pass
            traj, design, error, path = None, None, f"cannot plan: {type(err).__name__}: {err}", None
        conn.send(("plan", ticket, path, design, error, info))


def _unlink_all(paths) -> None:
    """Remove these files; one already gone (or not removable) is passed over."""
    for path in paths:
        try:
            os.unlink(path)
        except OSError:
            pass


def _mapped_trajectory(path: str, releaser: shm.Releaser, on_closed) -> LegTrajectory:
    """The plan, mapped (no copy). When the loop drops it, its mapping is released a piece a
    cycle (:class:`stewartd.runtime.shm.Releaser`: unmapping 178 MB of locked pages at once, and
    freeing them, cost 40-65 ms in one cycle), then ``on_closed`` hands the file back."""
    m = shm.MappedArray(path)
    t = m.array
    assert t is not None  # mapped just now (None once closed)
    traj = LegTrajectory(t[:, 0], *(t[:, 1 + 6 * j:7 + 6 * j] for j in range(6)))
    del t
    releaser.release_when_dropped(traj, m, on_closed=on_closed)
    return traj


class ProcessPlanner:
    """Plans in a child process (see the module docstring). Start it before the loop runs
    (the child is spawned fresh: it inherits no realtime priority or locked memory)."""

    inline = False

    def __init__(self, config_text: str, source: str = "<daemon config>",
                 releaser: shm.Releaser | None = None):
        import multiprocessing as mp

        #: releases the mapped plans a piece a cycle (the daemon steps it in its slack)
        self.releaser = releaser if releaser is not None else shm.Releaser()

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_worker, args=(child, config_text, source),
                                 name="stewartd-planner", daemon=True)
        # one thread of BLAS in the child: a plan must not spread over the loop's core too
        threads = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
        saved = {k: os.environ.get(k) for k in threads}
        os.environ.update({k: "1" for k in threads})
        try:
            self._proc.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        self._next = 1
        self._plans: list[tuple] = []
        self._summaries: list[tuple[int, dict]] = []

    def _send(self, message) -> int:
        ticket = self._next
        self._next += 1
        try:
            self._conn.send(message(ticket))
        except (OSError, ValueError) as err:
            raise PlanRefused(f"the planning process is not available ({err})") from None
        return ticket

    def submit(self, profile: Profile | ProfileRecipe, design_for: str | None = None) -> int:
        return self._send(lambda t: ("plan", t, profile, design_for))

    def _hand_back(self, mapped) -> None:
        """A plan's mapping is closed here: the child unlinks the file, so that freeing its
        pages (tens of ms for a long plan) happens there, not in the loop. If the child is gone,
        the file is freed here, a piece a cycle."""
        try:
            self._conn.send(("discard", (mapped.path,)))
        except (OSError, ValueError):
            try:
                self.releaser.add(shm.MappedArray(mapped.path), discard=True)
            except OSError:
                pass

    def discard(self, paths) -> None:
        """Remove files the loop no longer needs (uploads nobody ran), in the child: freeing a
        file of megabytes takes a while."""
        try:
            self._conn.send(("discard", tuple(paths)))
        except (OSError, ValueError):
            _unlink_all(paths)

    def summarise(self, path: str, k: int, name: str, excited_axes: dict, end_s: float,
                  completed: bool) -> int:
        return self._send(lambda t: ("summary", t, (path, k, name, excited_axes, end_s, completed)))

    def _drain(self, timeout_s: float = 0.0) -> None:
        try:
            while self._conn.poll(timeout_s):
                message = self._conn.recv()
                (self._plans if message[0] == "plan" else self._summaries).append(message[1:])
                timeout_s = 0.0
        except (EOFError, OSError) as err:
            raise PlanRefused(f"the planning process is not available ({err})") from None
        if not self._proc.is_alive() and not self._plans and not self._summaries:
            raise PlanRefused("the planning process has died")

    def poll(self) -> PlanResult | None:
        """The next plan, or None (never blocks)."""
        self._drain()
        if not self._plans:
            return None
        ticket, path, design, error, info = self._plans.pop(0)
        traj = _mapped_trajectory(path, self.releaser, self._hand_back) if path is not None else None
        return PlanResult(ticket, traj, design, error, info)

    def poll_summary(self) -> tuple[int, dict] | None:
        """The next run summary ``(ticket, summary)``, or None (never blocks)."""
        self._drain()
        return self._summaries.pop(0) if self._summaries else None

    def wait(self, timeout_s: float = 30.0) -> PlanResult | None:
        """Block for the next plan (tests)."""
        if not self._plans:
            self._drain(timeout_s)
        return self.poll()

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.kill()
        try:  # answers nobody took: their files go too
            self._drain()
        except PlanRefused:
            pass
        for _ticket, path, *_ in self._plans:
            if path is not None:
                try:
                    os.unlink(path)
                except OSError:
                    pass
        self._plans.clear()
        self._conn.close()
