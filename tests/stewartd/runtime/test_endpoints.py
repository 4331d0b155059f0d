"""The daemon serves a list of endpoints through one dispatcher: two real Unix sockets here,
each its own endpoint, in one daemon on the lockstep clock."""

from __future__ import annotations

import threading

import pytest

from stewartd.interfaces.client import Connection, DaemonRefused
from stewartd.interfaces.messages import COMMANDS
from stewartd.interfaces.unix_socket import CommandServer
from stewartd.runtime.assembly import assemble
from stewartd.runtime.daemon import Daemon, open_server


def test_every_command_has_one_handler_in_the_dispatcher(motion_bed, tmp_path):
    asm = assemble(motion_bed, "sil", lockstep=True)
    daemon = Daemon(asm, open_server(motion_bed, str(tmp_path / "a.sock")), clock="lockstep")
    try:
        assert set(daemon.handlers) == set(COMMANDS)
    finally:
        daemon.endpoints[0].close()
        asm.close()


def test_two_endpoints_one_dispatcher_and_deferred_answers_go_back_where_they_came_from(
        motion_bed, tmp_path):
    a, b = str(tmp_path / "a.sock"), str(tmp_path / "b.sock")
    asm = assemble(motion_bed, "sil", lockstep=True)
    ep_a = open_server(motion_bed, a)
    ep_b = CommandServer(b, None)  # a second endpoint with its own (default) limits; the
    # daemon gives it its handler
    daemon = Daemon(asm, [ep_a, ep_b], clock="lockstep")
    seen: dict = {}

    def client():
        try:
            with Connection(a, timeout_s=60) as ca, Connection(b, timeout_s=60) as cb:
                while ca.request("status")["state"] != "STANDBY":
                    pass
                # engage through b: planned, answered later, on b
                seen["engage"] = cb.request("engage")  # its answer: the plan was accepted
                while not ((st := ca.request("status"))["state"] == "ENGAGED" and not st["busy"]):
                    pass
                seen["state_a"] = st["state"]
                with pytest.raises(DaemonRefused) as info:  # the same rules on either
                    ca.request("engage")
                seen["refusal"] = info.value.code
                seen["peers"] = sorted(p.endpoint for p in ep_a.peers + ep_b.peers)
        except Exception as err:  # noqa: BLE001 (reported by the test body)
            seen["error"] = err
        finally:
            daemon.request_stop()

    t = threading.Thread(target=client)
    t.start()
    daemon.run(max_cycles=200_000)
    t.join(10)
    assert "error" not in seen, seen.get("error")
    assert seen["engage"]["state"] == "ENGAGING"
    assert seen["state_a"] == "ENGAGED"
    assert seen["refusal"] == "refused"  # engage needs STANDBY, whichever endpoint asks
    assert seen["peers"] == sorted([f"unix:{a}", f"unix:{b}"])
    assert asm.loop.state.value == "STANDBY"  # request_stop parked it
