"""The compiled hydraulic-aware law (stewartd.control.compiled.hydraulic_aware) against its numpy
code, the reference: sequences of cycles (the stream's and the pressure high-pass's filter states
carry from one cycle to the next) over every ablation switch, the three transducer layouts, the
valve's underlap or none, errors inside and outside the boundary layer, extending and
retracting, streamed and known commands, measured, non-finite and unbound pressures, and non-finite
inputs; the pressure buffer bound after ``use_compiled`` and rebound; and the loop, on the seeded
plant, driving the valves with the same volts cycle by cycle either way.
"""

from __future__ import annotations

import itertools
import tomllib
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from stewartd.control.controllers.hydraulic import HydraulicAwareController
from stewartd.control.design import compute_design
from stewartd.rig.loader import parse_rig
from tests.conftest import RIG_FILES
from tests.stewartd.control.engaged_run import engaged_run

compiled = pytest.importorskip("stewartd.control.compiled")  # numba

# the numpy path computes with NaN on purpose (missing pressures, non-finite inputs)
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

# Two sources of difference, both a few ulp: law 2's |e| and |e_dot| are BLAS dot products in
# numpy (summed in another order than the kernel's index order), and numpy's exp and tanh (the
# friction) are its own SIMD routines where the kernel calls libm's. Every other operation is
# the same IEEE operation in the same order (the same bits). 1e-12 relative is a thousand times
# a few ulp; the absolute floors (1e-9 N, the same in volts and in Pa of load) are for the
# components that cancel to near zero, and are a millionth of one DA step.
RTOL = 1e-12
ATOL_N = 1e-9

SWITCHES = ("flow_feedforward", "load_pressure_compensation", "valve_lag_compensation",
            "pressure_feedback", "friction_compensation", "stream_derivatives")
LAYOUTS = {
    "standard": None,  # every chamber, supply and return
    "no-chambers": [f"lvdt{i}" for i in range(1, 7)] + ["supply", "return"],
    "chambers-only": [f"lvdt{i}" for i in range(1, 7)]
    + [f"{c}{i}" for i in range(1, 7) for c in "ab"],
}


def _rig(layout: str = "standard", hydraulic: dict | None = None):
    data = tomllib.loads(RIG_FILES["motion-bed"].read_text())
    data["controller"].setdefault("hydraulic", {}).update(hydraulic or {})
    names = LAYOUTS[layout]
    if names is not None:
        data["io"]["ad_channels"] = names
        data["io"]["pressure_channels"] = None
    return parse_rig(data, "test")


@cache
def _design():
    return compute_design(_rig(), poses=np.zeros((1, 6)), v_max=0.1, a_max=0.5, samples=5,
                          velocity_samples=20)


@cache
def _pair(layout: str):
    """The law of the layout twice (built once: a law takes 50 ms): numpy's and the compiled."""
    rig = _rig(layout)
    return HydraulicAwareController(rig, _design()), HydraulicAwareController(rig, _design())


def _fresh(layout: str, switches: dict, underlap: bool):
    """The layout's pair as new, with these switches (attributes that the numpy code reads each
    cycle and the kernel when ``use_compiled`` is called) and the underlap or none."""
    pair = _pair(layout)
    for law in pair:
        for name, on in switches.items():
            setattr(law, name, on)
        if not law.chambers_measured:  # as the constructor decides for such a rig
            law.pressure_feedback = False
        law.underlap_v = (law.rig.hydraulics.valve_underlap_fraction * law.full_v
                          if underlap else 0.0)
        law.reset_filters()
        law._yd_prev[:] = law._f_prev[:] = law.friction_load_pa[:] = 0.0
        law.cycles = law.saturated_cycles = law.nonfinite_cycles = 0
        law.pressure_fallback_cycles = 0
        law.bind_pressures(np.full(14, np.nan))  # unbound, as a new law is
    reference, fast = pair
    assert not reference.use_compiled(False) and fast.use_compiled() and fast.compiled
    return reference, fast


def _same(reference, fast, k=None):
    msg = f"cycle {k}"
    fs = fast.force_scale_n_per_v
    np.testing.assert_allclose(fast.force_n, reference.force_n, rtol=RTOL, atol=ATOL_N,
                               err_msg=msg)
    np.testing.assert_allclose(fast.volts, reference.volts, rtol=RTOL, atol=ATOL_N / fs,
                               err_msg=msg)
    for name in ("feedback", "feedforward", "pressure"):
        np.testing.assert_allclose(fast.terms_v[name], reference.terms_v[name], rtol=RTOL,
                                   atol=ATOL_N / fs, err_msg=f"{msg}: {name}")
    np.testing.assert_allclose(fast.friction_load_pa, reference.friction_load_pa, rtol=RTOL,
                               atol=ATOL_N, err_msg=msg)
    assert fast.saturated == reference.saturated, msg
    assert (fast.cycles, fast.saturated_cycles, fast.nonfinite_cycles,
            fast.pressure_fallback_cycles) == (
        reference.cycles, reference.saturated_cycles, reference.nonfinite_cycles,
        reference.pressure_fallback_cycles), msg
    # the committed filter states (the next cycle's inputs)
    assert (fast._stream_primed, fast._hp_primed) == (reference._stream_primed,
                                                      reference._hp_primed), msg
    for name in ("_vs", "_as", "_yd_prev", "_hp", "_f_prev"):
        np.testing.assert_allclose(getattr(fast, name), getattr(reference, name), rtol=RTOL,
                                   atol=ATOL_N, err_msg=f"{msg}: {name}")


def vec(n, lo, hi):
    return arrays(np.float64, n, elements=st.floats(lo, hi, allow_nan=False,
                                                   allow_infinity=False))


HOVER = np.array([50e5, 60e5] * 6 + [108e5, 3e5])
EVENTS = ["ok", "ok", "ok", "nan-chamber", "inf-chamber", "nan-supply", "nan-return",
          "high-load", "rebind", "nan-command", "nan-measured"]

cycle = st.tuples(
    vec(6, -0.03, 0.03),  # law-2 position error (times the example's scale)
    vec(6, -0.3, 0.3),  # measured leg velocity
    vec(6, -0.3, 0.3),  # desired velocity (a known trajectory's)
    vec(6, -3.0, 3.0),  # desired acceleration (a known trajectory's)
    # a stream (y_dot_d = y_ddot_d = 0), a known trajectory, one at its reversal (y_dot_d = 0,
    # y_ddot_d not: known, not a stream)
    st.sampled_from(["stream", "known", "reversal"]),
    vec(14, -20e5, 20e5),  # pressure offsets from the hover
    st.sampled_from(EVENTS),
)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(sorted(LAYOUTS)), st.tuples(*[st.booleans()] * len(SWITCHES)),
       st.booleans(), st.sampled_from([1e-4, 1e-2, 1.0]), vec(6, -0.2, 0.2),
       st.sampled_from(["bound", "unbound"]), st.lists(cycle, min_size=1, max_size=25))
def test_the_compiled_law_follows_the_numpy_law_cycle_by_cycle(layout, on, underlap, scale, ramp,
                                                               binding, cycles):
    reference, fast = _fresh(layout, dict(zip(SWITCHES, on, strict=True)), underlap)
    buf = HOVER.copy()
    if binding == "bound":
        for law in (reference, fast):
            law.bind_pressures(buf)
    zero = np.zeros(6)
    for k, (err, y_dot, vd, ad, command, dp, event) in enumerate(cycles):
        y_d = 1.5 + ramp * (k * 1e-3)  # a command moving at the example's rate (+-0.2 m/s)
        y = y_d + err * scale
        if command == "stream":
            vd, ad = zero, zero
        elif command == "reversal":
            vd = zero
        np.add(HOVER, dp, out=buf)  # rewritten in place, as the loop does
        if event == "nan-chamber":
            buf[k % 12] = np.nan
        elif event == "inf-chamber":
            buf[(5 * k) % 12] = np.inf
        elif event == "nan-supply":
            buf[12] = np.nan
        elif event == "nan-return":
            buf[13] = np.nan
        elif event == "high-load":  # p_L beyond the supply: the land drop at its floor
            buf[0:12:2], buf[1:12:2] = 115e5, 0.0
        elif event == "rebind":  # a new buffer (a law bound again): both read it at once
            buf = HOVER + dp[::-1]
            for law in (reference, fast):
                law.bind_pressures(buf)
        elif event == "nan-command":
            y_d = y_d.copy()
            y_d[k % 6] = np.nan
        elif event == "nan-measured":
            y_dot = y_dot.copy()
            y_dot[k % 6] = np.nan
        reference.update(y, y_dot, y_d, vd, ad)
        fast.update(y, y_dot, y_d, vd, ad)
        _same(reference, fast, k)


@pytest.mark.parametrize("part", SWITCHES + ("all",))
def test_each_switch_from_the_rig_file(part):
    """Built from a rig file with one part on (and all of them): the kernel takes the law's
    parts as the constructor decided them, for a stream and then a known trajectory."""
    parts = {s: (part in (s, "all")) for s in SWITCHES}
    rig = _rig("standard", parts)
    reference, fast = HydraulicAwareController(rig, _design()), HydraulicAwareController(rig,
                                                                                        _design())
    assert fast.use_compiled()
    rng = np.random.default_rng(7)
    buf = HOVER.copy()
    reference.bind_pressures(buf)
    fast.bind_pressures(buf)
    zero = np.zeros(6)
    for k in range(80):
        t = k * 1e-3
        y_d = 1.5 + 0.02 * np.sin(2 * np.pi * 1.0 * t + np.arange(6))
        y = y_d + rng.normal(0.0, 1e-3, 6)
        y_dot = rng.normal(0.0, 0.05, 6)
        vd = 0.02 * 2 * np.pi * np.cos(2 * np.pi * t + np.arange(6)) if k >= 40 else zero
        ad = -0.02 * (2 * np.pi) ** 2 * np.sin(2 * np.pi * t + np.arange(6)) if k >= 40 else zero
        np.add(HOVER, rng.normal(0.0, 2e4, 14), out=buf)
        reference.update(y, y_dot, y_d, vd, ad)
        fast.update(y, y_dot, y_d, vd, ad)
        _same(reference, fast, k)
    assert np.abs(fast.volts).max() > 0.0


def _law_pair(layout="standard"):
    rig = _rig(layout)
    return HydraulicAwareController(rig, _design()), HydraulicAwareController(rig, _design())


def _drive(reference, fast, buffers, cycles=30, start=0):
    zero = np.zeros(6)
    for k in range(start, start + cycles):
        y_d = np.full(6, 1.5) + 0.03 * k * 1e-3
        y = y_d + 1e-4 * np.sin(k + np.arange(6))
        for buf in buffers:
            buf[0:12:2] = 50e5 + 2e4 * np.sin(0.3 * k + np.arange(6))
        reference.update(y, zero, y_d, zero, zero)
        fast.update(y, zero, y_d, zero, zero)
        _same(reference, fast, k)


def test_pressures_bound_after_use_compiled_and_rebound():
    """The loop binds its buffer when it is built and compiles after (and rebinds a run's new
    law): the kernel reads whatever buffer is bound at the call, in place."""
    reference, fast = _law_pair()
    assert fast.use_compiled()
    _drive(reference, fast, [], cycles=3)  # unbound: NaN pressures, the fallback counted
    assert fast.pressure_fallback_cycles == 3
    buf = HOVER.copy()
    reference.bind_pressures(buf)
    fast.bind_pressures(buf)  # after use_compiled
    _drive(reference, fast, [buf], start=3)
    assert fast.pressure_fallback_cycles == 3 and np.abs(fast.terms_v["pressure"]).max() > 0
    other = HOVER + 1e5
    reference.bind_pressures(other)
    fast.bind_pressures(other)
    _drive(reference, fast, [other], start=33)
    # a run's law (with_design) is compiled and then bound, as the loop does
    again = fast.with_design(fast.design)
    assert again.compiled and again is not fast
    ref_again = reference.with_design(reference.design)
    assert not ref_again.compiled
    _drive(ref_again, again, [], cycles=2)
    assert again.pressure_fallback_cycles == 2
    for law in (ref_again, again):
        law.bind_pressures(other)
    _drive(ref_again, again, [other], start=2)
    assert again.pressure_fallback_cycles == 2


def test_either_form_takes_over_from_the_other_and_reset_filters():
    """The filter states and the counter are the law's own arrays, updated in place: switching
    to numpy and back mid-run, and reset_filters, leave the two laws in step."""
    reference, fast = _law_pair()
    buf = HOVER.copy()
    reference.bind_pressures(buf)
    fast.bind_pressures(buf)
    assert fast.use_compiled()
    _drive(reference, fast, [buf], cycles=10)
    assert not fast.use_compiled(False)
    _drive(reference, fast, [buf], cycles=7, start=10)  # numpy (it swaps its state arrays)
    assert fast.use_compiled()
    _drive(reference, fast, [buf], cycles=10, start=17)
    for law in (reference, fast):
        law.reset_filters()
    _drive(reference, fast, [buf], cycles=10, start=27)
    buf[3] = np.nan
    _drive(reference, fast, [buf], cycles=1, start=37)
    assert fast.pressure_fallback_cycles == 1 == reference.pressure_fallback_cycles


def test_one_signature_and_read_only_rows():
    """Read-only trajectory rows and the loop's writable buffers are taken by the one compiled
    signature: nothing is compiled in a cycle."""
    reference, fast = _law_pair()
    assert fast.use_compiled()
    traj = np.linspace(1.49, 1.51, 18).reshape(3, 6)
    traj.flags.writeable = False
    y = np.full(6, 1.5)
    buf = HOVER.copy()
    buf.flags.writeable = False  # a law never writes the pressures
    for law in (reference, fast):
        law.bind_pressures(buf)
    for row in (0, 1, 2):
        reference.update(y, traj[0] * 0.0, traj[row], traj[1] * 0.01, traj[2] * 0.0)
        fast.update(y, traj[0] * 0.0, traj[row], traj[1] * 0.01, traj[2] * 0.0)
        _same(reference, fast, row)
    assert len(compiled.hydraulic_aware.signatures) == 1
    assert len(compiled.HYDRAULIC_PARAMS) == len(set(compiled.HYDRAULIC_PARAMS))


def test_every_switch_combination_on_a_fixed_sequence():
    """All 64 combinations of the six parts on each layout, on one deterministic sequence (a
    stream, then a known trajectory, a NaN chamber pressure, a NaN command)."""
    for layout in sorted(LAYOUTS):
        for on in itertools.product([False, True], repeat=len(SWITCHES)):
            reference, fast = _fresh(layout, dict(zip(SWITCHES, on, strict=True)), True)
            buf = HOVER.copy()
            for law in (reference, fast):
                law.bind_pressures(buf)
            zero = np.zeros(6)
            for k in range(12):
                y_d = 1.5 - 0.05 * k * 1e-3 + 0.01 * np.arange(6)
                y = y_d + 2e-3 * np.cos(k + np.arange(6))
                y_dot = np.linspace(-0.1, 0.1, 6)
                vd = np.linspace(0.1, -0.1, 6) if k >= 6 else zero
                ad = np.full(6, 0.5) if k >= 6 else zero
                np.add(HOVER, 1e4 * np.sin(k + np.arange(14)), out=buf)
                if k == 8:
                    buf[5] = np.nan
                if k == 9:
                    y_d = y_d.copy()
                    y_d[2] = np.nan
                reference.update(y, y_dot, y_d, vd, ad)
                fast.update(y, y_dot, y_d, vd, ad)
                _same(reference, fast, (layout, on, k))


# ---------------------------------------------------------------------------------------------
# The loop


def test_the_compiled_hydraulic_loop_drives_the_plant_as_the_numpy_loop_does():
    """The hydraulic-aware law in the loop (its run's law made by with_design, compiled, then
    bound to the loop's pressures), every stage compiled, against every stage numpy on the
    same seeded plant: the same valve volts cycle by cycle (the plant's 12-bit AD quantises
    what an ulp of difference could change; test_compiled_control.py's loop test says so)."""
    fast, law_fast, v_fast, loop = engaged_run(True, 2000, "hydraulic-aware")
    assert fast.compiled and law_fast.compiled and isinstance(law_fast, HydraulicAwareController)
    assert law_fast.pressures_pa is loop.pressures_pa
    ref, law_ref, v_ref, _ = engaged_run(False, 2000, "hydraulic-aware")
    assert not law_ref.compiled and type(law_ref) is type(law_fast)
    assert np.abs(v_ref).max() > 0.5  # the profile moved the valves
    assert np.abs(law_fast.terms_v["pressure"]).max() > 0  # the measured pressures were read
    np.testing.assert_allclose(v_fast, v_ref, rtol=0, atol=1e-9)
    assert law_fast.pressure_fallback_cycles == law_ref.pressure_fallback_cycles
    assert (law_fast.cycles, law_fast.saturated_cycles, law_fast.nonfinite_cycles) == (
        law_ref.cycles, law_ref.saturated_cycles, law_ref.nonfinite_cycles)
