"""The compiled forward kinematics (stewartd.rig.compiled, numba) against the numpy solver, the
reference: the same poses, iteration counts and outcomes, on both rigs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.rig.kinematics import solver_of
from stewartd.rig.loader import load_rig
from tests.conftest import RIG_FILES

pytest.importorskip("numba")

# Both solvers run the same Newton iteration in a different order of floating-point
# operations: iterates differ by rounding (1e-16 m), and the final iterates, each within the
# 1e-11 m tolerance of the lengths, by at most cond(J) times that: 1e-9 leaves a margin of 10.
POSE_ATOL = 1e-9


def _pair(path, overrides=None):
    """Two solvers of one rig: numpy's and the compiled one (fresh rigs: the session's are
    shared with tests that assemble loops)."""
    numpy_solver = solver_of(load_rig(path, overrides))
    compiled_solver = solver_of(load_rig(path, overrides))
    assert compiled_solver.use_compiled() and compiled_solver.compiled
    assert not numpy_solver.compiled
    return numpy_solver, compiled_solver


@pytest.fixture(scope="module", params=sorted(RIG_FILES))
def solvers(request):
    return _pair(RIG_FILES[request.param])


unit = st.floats(-1.0, 1.0)


@settings(max_examples=60, deadline=None)
@given(st.lists(unit, min_size=6, max_size=6), st.lists(unit, min_size=6, max_size=6),
       st.sampled_from([1e-6, 1e-3, 3e-2]))
def test_compiled_fk_finds_the_numpy_pose(solvers, shape, direction, offset):
    numpy_solver, compiled_solver = solvers
    scale = np.array([0.1, 0.1, 0.06, 0.12, 0.12, 0.12])
    pose = np.array(shape) * scale * 0.8
    lengths = numpy_solver.inverse(pose)
    guess = pose + offset * np.array(direction)
    a = numpy_solver.solve_forward(lengths, guess)
    numpy_solver._memo = None  # each from the guess itself, not from the last solve's iterate
    b = compiled_solver.solve_forward(lengths, guess)
    assert a.converged and b.converged, (a, b)
    assert a.iterations == b.iterations
    np.testing.assert_allclose(b.pose, pose, atol=POSE_ATOL)
    np.testing.assert_allclose(b.pose, a.pose, atol=POSE_ATOL)
    assert b.residual_m <= compiled_solver.tolerance_m
    assert compiled_solver.last is b


def test_compiled_fk_tracks_a_path_warm_started_as_the_loop_does(solvers):
    """The loop's use: each solve from the last pose, lengths quantised as the 12-bit LVDTs
    give them (so some steps have no change at all)."""
    numpy_solver, compiled_solver = solvers
    t = np.arange(0.0, 2.0, 0.001)
    poses = np.zeros((len(t), 6))
    poses[:, 3] = 0.05 * np.sin(2 * np.pi * 0.6 * t)
    poses[:, 2] = 0.03 * np.sin(2 * np.pi * 1.1 * t)
    lsb = 0.4 / 4096
    guess_a = guess_b = numpy_solver.neutral_pose
    for pose in poses[::7]:
        lengths = np.round(numpy_solver.inverse(pose) / lsb) * lsb
        a = numpy_solver.solve_forward(lengths, guess_a)
        b = compiled_solver.solve_forward(lengths, guess_b)
        assert a.converged and b.converged
        np.testing.assert_allclose(b.pose, a.pose, atol=POSE_ATOL)
        guess_a, guess_b = a.pose, b.pose


def test_unreachable_lengths_fail_alike(solvers):
    numpy_solver, compiled_solver = solvers
    # one leg five times the others: further than any two joints of the platform are apart
    lengths = numpy_solver.inverse(numpy_solver.neutral_pose)
    lengths[0] *= 5.0
    a = numpy_solver.solve_forward(lengths)
    b = compiled_solver.solve_forward(lengths)
    assert not a.converged and not b.converged
    assert b.reason and b.reason.split()[0] == a.reason.split()[0], (a.reason, b.reason)
    assert np.all(np.isfinite(b.pose)) and b.residual_m > 0.1


def test_the_iteration_limit_is_the_rigs(solvers):
    path = RIG_FILES["motion-bed"]
    numpy_solver, compiled_solver = _pair(path, ["kinematics.fk_max_iterations=1"])
    pose = np.array([0.05, -0.04, 0.03, 0.1, -0.08, 0.12])
    lengths = numpy_solver.inverse(pose)
    a = numpy_solver.solve_forward(lengths)
    b = compiled_solver.solve_forward(lengths)
    assert not a.converged and not b.converged
    assert a.reason == b.reason == "no convergence in 1 iterations"
    np.testing.assert_allclose(b.pose, a.pose, atol=1e-12)


def test_bad_input_is_refused_before_the_kernel(solvers):
    _, compiled_solver = solvers
    r = compiled_solver.solve_forward([1.5, 1.5, np.nan, 1.5, 1.5, 1.5])
    assert not r.converged and "six finite positive numbers" in r.reason
    good = compiled_solver.inverse(compiled_solver.neutral_pose)
    r = compiled_solver.solve_forward(good, [np.inf] * 6)  # a useless guess: from neutral
    assert r.converged
    np.testing.assert_allclose(r.pose, 0.0, atol=POSE_ATOL)


def test_the_guess_is_never_modified(solvers):
    _, compiled_solver = solvers
    guess = np.full(6, 0.01)
    before = guess.copy()
    r = compiled_solver.solve_forward(compiled_solver.inverse(np.zeros(6)), guess)
    assert r.converged and r.pose is not guess
    np.testing.assert_array_equal(guess, before)


def test_use_compiled_false_goes_back_to_numpy(solvers):
    path = RIG_FILES["prototype"]
    solver = solver_of(load_rig(path))
    assert solver.use_compiled()
    assert not solver.use_compiled(False) and not solver.compiled
