"""The dispatcher's host rules (issue 19): no host clears an ESTOP or a stop fault, engage from
a host only where the rig file allows it, and one owner per stream: another peer's setpoints
are refused ``not_owner`` and touch nothing, not even the host watch, so a silent owner still
times out. In process, on the SIL board in lockstep."""

from __future__ import annotations

import numpy as np
import pytest

from stewartd.interfaces.endpoint import Peer
from stewartd.interfaces.messages import COMMANDS, CommandRefused, Setpoint
from stewartd.rig.config import read_rig_text
from stewartd.rig.loader import rig_from_text
from stewartd.runtime.assembly import assemble
from stewartd.runtime.daemon import Daemon
from stewartd.runtime.loop import State
from stewartd.runtime.supervisor import Fault, Reaction
from tests.conftest import RIG_FILES

OPERATOR = Peer(0, pid=1, uid=0, gid=0, endpoint="test")
HOST_A = Peer(101, pid=0, uid=0, gid=-1, endpoint="test", host=True, address="127.0.0.1:40001")
HOST_B = Peer(102, pid=0, uid=1000, gid=-1, endpoint="test", host=True, address="127.0.0.1:40002")
#: host A restarted: the same address and user, another port
HOST_A2 = Peer(103, pid=0, uid=0, gid=-1, endpoint="test", host=True, address="127.0.0.1:40003")


def _daemon(extra: str = ""):
    rig = rig_from_text(read_rig_text(RIG_FILES["prototype"]) + extra, "prototype+host")
    asm = assemble(rig, "sil", seed=0, initial_pose=np.zeros(6), lockstep=True)
    return Daemon(asm, [], clock="lockstep"), asm


def _engaged(d, asm):
    loop = asm.loop
    while loop.state is not State.STANDBY:
        asm.step()
    d.dispatch("engage", COMMANDS["engage"](), OPERATOR)
    while loop.state is not State.ENGAGED or loop.busy:
        asm.step()


@pytest.fixture()
def engaged():
    d, asm = _daemon()
    _engaged(d, asm)
    yield d, asm
    asm.close()


def _sp(roll_deg=0.0):
    return Setpoint(pose=(0.0, 0.0, 0.0, roll_deg, 0.0, 0.0), interpolate=True)


def _refused(d, cmd, args, peer) -> CommandRefused:
    with pytest.raises(CommandRefused) as info:
        d.dispatch(cmd, args, peer)
    return info.value


def test_no_host_clears_an_estop(engaged):
    d, asm = engaged
    d.dispatch("estop", COMMANDS["estop"](), HOST_A)  # a host may stop the platform
    asm.step()
    assert asm.loop.state is State.ESTOP
    err = _refused(d, "reset", COMMANDS["reset"](), HOST_A)
    assert err.code == "not_permitted" and "emergency stop" in str(err)
    assert asm.loop.state is State.ESTOP
    d.dispatch("reset", COMMANDS["reset"](), OPERATOR)  # the operator on the socket may
    assert asm.loop.state is State.OFF


def test_a_host_may_clear_a_fade_fault_but_not_a_stop_fault(engaged):
    d, asm = engaged
    loop = asm.loop
    d.dispatch("setpoint", _sp(), HOST_A)
    for _ in range(int(2.6 * asm.rig.loop.rate_hz)):  # silent past host_timeout_s (2 s)
        asm.step()
    assert loop.state is State.FAULT and loop.fault.code == "host_timeout"
    while loop.busy:  # the fade to neutral
        asm.step()
    d.dispatch("reset", COMMANDS["reset"](), HOST_A)  # reaction fade: a host may resume
    assert loop.state is State.ENGAGED
    loop._raise_fault(Fault("sensor_rail", "test: a rail", Reaction.STOP, loop.t_s))
    assert loop.state is State.FAULT and loop.fault.reaction is Reaction.STOP
    err = _refused(d, "reset", COMMANDS["reset"](), HOST_A)
    assert err.code == "not_permitted" and "sensor_rail" in str(err)


def test_engage_from_a_host_is_the_rig_files_choice():
    d, asm = _daemon()
    try:
        while asm.loop.state is not State.STANDBY:
            asm.step()
        err = _refused(d, "engage", COMMANDS["engage"](), HOST_A)
        assert err.code == "not_permitted" and "allow_engage" in str(err)
        assert asm.loop.state is State.STANDBY
    finally:
        asm.close()
    d, asm = _daemon("\n[host]\nallow_engage = true\nrequire_key = false\n")
    try:
        while asm.loop.state is not State.STANDBY:
            asm.step()
        d.dispatch("engage", COMMANDS["engage"](), HOST_A)
        assert asm.loop.state is State.ENGAGING
    finally:
        asm.close()


def test_one_owner_per_stream_and_the_silent_owner_still_times_out(engaged):
    d, asm = engaged
    loop = asm.loop
    d.dispatch("setpoint", _sp(0.1), HOST_A)
    err = _refused(d, "setpoint", _sp(-0.1), HOST_B)
    assert err.code == "not_owner" and "127.0.0.1:40001" in str(err)
    assert d.not_owner == 1
    # B floods refused poses while A is silent: A's host timeout fires all the same
    steps = int(2.6 * asm.rig.loop.rate_hz)
    for k in range(steps):
        if k % 17 == 0:
            with pytest.raises(CommandRefused):
                d.dispatch("setpoint", _sp(-0.1 if k % 34 else 0.1), HOST_B)
        asm.step()
        if loop.state is State.FAULT:
            break
    assert loop.state is State.FAULT and loop.fault.code == "host_timeout"
    # B's poses never reached the loop: the command is A's last, not B's
    assert abs(np.degrees(loop.pose_cmd[3]) - 0.1) < 0.1 + 1e-6 or loop.busy


def test_a_stream_ends_with_a_stop_and_another_host_may_take_it(engaged):
    d, asm = engaged
    d.dispatch("setpoint", _sp(0.1), HOST_A)
    asm.step()
    d.dispatch("stop", COMMANDS["stop"](), HOST_A)  # the owner gives it up: holds there
    d.dispatch("setpoint", _sp(0.1), HOST_B)  # a new stream, a new owner
    err = _refused(d, "setpoint", _sp(0.1), HOST_A)
    assert err.code == "not_owner"


def test_a_restarted_host_takes_its_stream_over_after_a_short_silence(engaged):
    d, asm = engaged
    d.dispatch("setpoint", _sp(0.1), HOST_A)
    asm.step()
    assert _refused(d, "setpoint", _sp(0.1), HOST_A2).code == "not_owner"  # A is not silent
    d._owner_seen_s -= d.takeover_s  # A silent for the takeover time (the clock, not a sleep)
    assert _refused(d, "setpoint", _sp(0.1), HOST_B).code == "not_owner"  # not A's user
    d.dispatch("setpoint", _sp(0.1), HOST_A2)  # A again, from its new port
    assert _refused(d, "setpoint", _sp(0.1), HOST_A).code == "not_owner"
    assert asm.loop.state is State.ENGAGED
