"""The compiled control stages (stewartd.control.compiled, numba) against their numpy code, the
reference: the three laws with the base class's output stage, the velocity estimator and the
channel map; and the loop, which runs them all compiled, against the loop that runs numpy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from stewartd.control.channels import ChannelMap
from stewartd.control.controllers import make_controller
from stewartd.control.design import compute_design
from stewartd.control.estimator import VelocityEstimator
from stewartd.rig.loader import load_rig
from tests.conftest import RIG_FILES
from tests.stewartd.control.engaged_run import engaged_run

pytest.importorskip("numba")

# The kernels sum the dot products (|e|, |e_dot|, |mu|) and the 6x12 products of law 1 in
# index order where numpy's BLAS may pair them otherwise: a few ulp of each sum, which the
# law's gains carry to the force. 1e-12 relative (and 1e-9 N / 1e-12 V absolute, for the
# components that cancel to near zero) is a thousand times that and a millionth of one DA step.
RTOL = 1e-12
ATOL_N = 1e-9


def vec6(lo, hi):
    return arrays(np.float64, 6, elements=st.floats(lo, hi, allow_nan=False, allow_infinity=False))


@pytest.fixture(scope="module")
def rig():
    return load_rig(RIG_FILES["motion-bed"])


@pytest.fixture(scope="module")
def design(rig):
    return compute_design(rig, poses=np.zeros((1, 6)), v_max=0.1, a_max=0.5, samples=5,
                          velocity_samples=20)


@pytest.fixture(scope="module", params=["pd", "robust-geometric", "robust-lyapunov"])
def laws(request, rig, design):
    """The same law twice: numpy's and the compiled one."""
    d = design if request.param != "pd" else None
    reference, fast = make_controller(request.param, rig, d), make_controller(request.param, rig, d)
    assert fast.use_compiled() and fast.compiled
    assert not reference.compiled
    return reference, fast


def _same_update(reference, fast, *args):
    a = reference.update(*args).copy()
    b = fast.update(*args)
    np.testing.assert_allclose(fast.force_n, reference.force_n, rtol=RTOL, atol=ATOL_N)
    np.testing.assert_allclose(b, a, rtol=RTOL, atol=ATOL_N / fast.force_scale_n_per_v)
    assert fast.saturated == reference.saturated
    assert (fast.cycles, fast.saturated_cycles, fast.nonfinite_cycles) == (
        reference.cycles, reference.saturated_cycles, reference.nonfinite_cycles)
    return b


# errors from a tenth of a millimetre (inside the boundary layers) to 30 mm (the valves at
# their rails), leg velocities up to 0.5 m/s
@settings(max_examples=150, deadline=None)
@given(vec6(1.3, 1.7), vec6(-0.03, 0.03), vec6(-0.5, 0.5), vec6(-0.5, 0.5), vec6(-2, 2),
       st.sampled_from([1e-4, 1e-2, 1.0]))
def test_each_compiled_law_gives_the_numpy_volts(laws, y, dy, yd, ydd, yddd, scale):
    reference, fast = laws
    y_d = y + dy * scale
    _same_update(reference, fast, y, yd * scale, y_d, ydd, yddd)


def test_the_compiled_laws_saturate_and_refuse_nonfinite_as_numpy_does(laws):
    reference, fast = laws
    y = np.full(6, 1.5)
    zero = np.zeros(6)
    far = y + np.array([0.2, -0.2, 0.0, 0.0, 0.0, 0.0])  # 200 mm: both rails
    volts = _same_update(reference, fast, y, zero, far, zero, zero)
    lo, hi = fast.rig.io.da_range_v
    assert fast.saturated and volts.min() == lo and volts.max() == hi
    bad = y.copy()
    bad[3] = math.nan
    volts = _same_update(reference, fast, bad, zero, y, zero, zero)
    assert fast.nonfinite_cycles == 1 and not fast.saturated
    assert not volts.any() and not fast.force_n.any()


def test_a_read_only_trajectory_row_is_a_valid_input(laws):
    """The loop hands the law rows of read-only trajectory arrays: the kernel's signature takes
    them as they are (no copy, no new compilation)."""
    reference, fast = laws
    traj = np.linspace(1.49, 1.51, 12).reshape(2, 6)
    traj.flags.writeable = False
    y, zero = np.full(6, 1.5), np.zeros(6)
    _same_update(reference, fast, y, zero, traj[1], traj[0] * 0.0 + 0.01, zero)


def test_with_design_keeps_the_compiled_choice(rig, design):
    law = make_controller("robust-geometric", rig, design)
    assert law.with_design(design).compiled is False
    law.use_compiled()
    again = law.with_design(design)
    assert again.compiled and again.design is design and again is not law


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-0.01, 0.01), min_size=60, max_size=60))
def test_the_compiled_estimator_follows_the_numpy_filter(rig, steps):
    reference, fast = VelocityEstimator(rig), VelocityEstimator(rig)
    assert fast.use_compiled() and not reference.compiled
    y = np.full(6, 1.5) + np.linspace(0, 0.01, 6)
    for k, s in enumerate(steps):
        y = y + s * np.array([1, -1, 0.5, 2, -0.3, 0.0])
        a = reference.update(y).copy()
        b = fast.update(y)
        # a 2x2 times 2x6 product and one sum per state: the two orders differ by an ulp of
        # the state (1.5 m: 2e-16 m), which the filter's w^2 gain makes 1e-13 m/s
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-11, err_msg=f"sample {k}")


def test_the_raw_difference_estimator_stays_numpy(rig):
    raw = load_rig(RIG_FILES["motion-bed"], ['estimator.kind="raw-difference"'])
    assert VelocityEstimator(raw).use_compiled() is False


LAYOUTS = {
    "standard": None,
    # LVDTs after the pressures, no return transducer, A-chambers only on legs 1-3
    "gathered": ["supply", "a1", "b1", "a2", "b2", "a3", "b3", "a4", "a5", "a6",
                 "lvdt6", "lvdt5", "lvdt4", "lvdt3", "lvdt2", "lvdt1", "aux_temp"],
}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_the_compiled_channel_map_reads_what_numpy_reads(layout):
    names = LAYOUTS[layout]
    overrides = None if names is None else [f"io.ad_channels={names!r}".replace("'", '"'),
                                            "io.pressure_channels=10"]
    r = load_rig(RIG_FILES["motion-bed"], overrides)
    reference, fast = ChannelMap(r), ChannelMap(r)
    assert fast.use_compiled()
    rng = np.random.default_rng(3)
    n = r.channel_layout.count
    missing = ~r.channel_layout.pressure_present
    for _ in range(20):
        volts = rng.uniform(0.0, 10.0, n)
        y_a, p_a = np.empty(6), np.full(14, np.nan)
        y_b, p_b = np.empty(6), np.full(14, np.nan)
        reference.read_into(volts, y_a, p_a)
        fast.read_into(volts, y_b, p_b)
        np.testing.assert_array_equal(y_b, y_a)  # the same two operations: bit for bit
        np.testing.assert_array_equal(p_b, p_a)
        assert np.isnan(p_b[missing]).all() and not np.isnan(p_b[~missing]).any()
        # and read_into is the map's reading functions, in place
        np.testing.assert_array_equal(y_a, reference.leg_lengths_m(volts))
        np.testing.assert_array_equal(p_a, reference.pressures_pa(volts))


def test_the_compiled_loop_drives_the_plant_as_the_numpy_loop_does():
    """Every stage compiled (and a run's redesigned law too) against every stage numpy, on the
    same seeded plant: the same valve volts cycle by cycle. Each stage agrees to 1e-12
    relative (above); the plant's 12-bit AD quantises the measured lengths, so ulp-sized
    differences in the volts do not reach the next cycle's sample unless a leg sits within
    an ulp of a code boundary, and 2 s of the paper's profile never does."""
    fast, law_fast, v_fast, loop = engaged_run(True, 2000)
    assert fast.compiled and law_fast.compiled and loop.channels.compiled and loop.estimator.compiled
    ref, law_ref, v_ref, loop_ref = engaged_run(False, 2000)
    assert not (ref.compiled or law_ref.compiled or loop_ref.channels.compiled
                or loop_ref.estimator.compiled)
    assert law_fast is not law_ref and type(law_fast) is type(law_ref)
    assert np.abs(v_ref).max() > 0.5  # the profile moved the valves
    np.testing.assert_allclose(v_fast, v_ref, rtol=0, atol=1e-9)
