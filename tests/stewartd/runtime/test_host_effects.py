"""Special effects through the daemon's dispatcher: ``[host.effects]`` rides on the cueing's
poses, ``effect`` fades one in and out, and a name that is not configured is refused."""

from __future__ import annotations

import numpy as np
import pytest

from stewartd.interfaces.endpoint import Peer
from stewartd.interfaces.messages import CommandRefused, Cue, Effect
from stewartd.rig.config import read_rig_text
from stewartd.rig.loader import rig_from_text
from stewartd.runtime.assembly import assemble
from stewartd.runtime.daemon import Daemon
from stewartd.runtime.loop import State
from tests.conftest import RIG_FILES

EFFECTS = """
[host]
cueing_rate_hz = 60.0
[[host.effects.sines]]
name = "engine"
frequency_hz = 2.0
amplitude_deg = [0.5, 0.0, 0.0]
fade_s = 0.25
enabled = false
"""
G = 9.80665
PEER = Peer(0, pid=0, uid=0, gid=0, endpoint="test")


@pytest.fixture()
def daemon():
    rig = rig_from_text(read_rig_text(RIG_FILES["motion-bed"]) + EFFECTS, "motion-bed+effects")
    # the hydraulic-aware law: effects are 2-20 Hz, beyond the paper laws' bandwidth (the motion
    # bed's configured robust-geometric drives a leg past the leg-speed limit on this 2 Hz,
    # 0.5 deg sine: the supervisor stops it)
    asm = assemble(rig, "sil", controller="hydraulic-aware", seed=0, initial_pose=np.zeros(6),
                   lockstep=True)
    d = Daemon(asm, [], clock="lockstep")
    loop = asm.loop
    while loop.state is not State.STANDBY:
        asm.step()
    loop.engage()
    while loop.state is not State.ENGAGED or loop.busy:
        asm.step()
    yield d, asm
    asm.close()


def _cue_for(d, asm, seconds):
    """Rest cues at 60 Hz; the commanded roll each cycle."""
    roll = []
    for k in range(int(seconds * 1000)):
        if k % 17 == 0:  # about 60 Hz on the 1 kHz loop
            d.dispatch("cue", Cue(specific_force_m_s2=(0.0, 0.0, -G), angular_rate_rad_s=(0.0, 0.0, 0.0)), PEER)
        asm.step()
        roll.append(asm.loop.pose_cmd[3])
    return np.degrees(np.array(roll))


def test_an_effect_rides_on_the_cues_faded_in_and_out(daemon):
    d, asm = daemon
    quiet = _cue_for(d, asm, 0.5)
    assert np.abs(quiet).max() < 1e-9  # rest cues and the effect off: neutral
    assert d.dispatch("effect", Effect(name="engine", enabled=True), PEER)["enabled"] is True
    on = _cue_for(d, asm, 2.0)[1000:]  # past the 0.25 s fade
    # a 2 Hz sine of 0.5 deg, sampled at the host's 60 Hz and interpolated: its peaks within
    # the interpolation's corner cutting (1 - cos(pi 2 / 60) of the amplitude, 0.5 %) and 10 %
    assert 0.45 < on.max() < 0.55 and -0.55 < on.min() < -0.45
    d.dispatch("effect", Effect(name="engine", enabled=False), PEER)
    off = _cue_for(d, asm, 1.0)[500:]  # the fade out done
    assert np.abs(off).max() < 1e-6
    assert asm.loop.state is State.ENGAGED and asm.loop.fault is None


def test_an_effect_not_configured_is_refused_by_name(daemon):
    d, _ = daemon
    with pytest.raises(CommandRefused) as err:
        d.dispatch("effect", Effect(name="buffet", enabled=True), PEER)
    assert err.value.field == "args.name" and "buffet" in err.value.message
    assert "engine" in err.value.message  # the names there are


def test_a_bad_effects_table_is_refused_with_its_key_path():
    from stewartd.errors import ConfigError

    bad = EFFECTS + "\n[[host.effects.sines]]\nname = \"engine\"\nfrequency_hz = 3.0\n"
    with pytest.raises(ConfigError) as err:
        rig_from_text(read_rig_text(RIG_FILES["motion-bed"]) + bad, "bad.toml")
    assert "host.effects" in str(err.value) and "engine" in str(err.value)


def _cueing_toml(cfg: dict) -> str:
    """A cueing config as the rig file's [host.cueing] tables."""
    def value(v):
        return ("true" if v else "false") if isinstance(v, bool) else (
            f'"{v}"' if isinstance(v, str) else repr(float(v)) if isinstance(v, float) else str(v))
    top = [f"{k} = {value(v)}" for k, v in cfg.items() if not isinstance(v, dict)]
    out = ["[host.cueing]", *top]
    for k, v in cfg.items():
        if isinstance(v, dict):
            out += [f"[host.cueing.{k}]", *(f"{kk} = {value(vv)}" for kk, vv in v.items())]
    return "\n".join(out) + "\n"


def test_the_washout_parameters_in_full_in_the_rig_file():
    """[host.cueing] in place of a preset: the daemon's washout is built from it (here the
    conservative preset with no surge at all), and a bad value is refused by its key path."""
    from stewartd.control.cueing import PRESETS

    cfg = PRESETS["conservative"].model_dump()
    cfg["surge"]["gain"] = 0.0
    text = read_rig_text(RIG_FILES["motion-bed"]) + "\n[host]\n" + _cueing_toml(cfg).replace("[host.cueing]\n", "cueing_rate_hz = 60.0\n[host.cueing]\n", 1)
    rig = rig_from_text(text, "custom-cueing")
    assert rig.host.cueing.surge.gain == 0.0 and rig.host.cueing == PRESETS["conservative"].model_copy(
        update={"surge": PRESETS["conservative"].surge.model_copy(update={"gain": 0.0})})
    asm = assemble(rig, "sil", seed=0, initial_pose=np.zeros(6), lockstep=True)
    try:
        d = Daemon(asm, [], clock="lockstep")
        assert d._washout.config is rig.host.cueing
    finally:
        asm.close()
    from stewartd.errors import ConfigError

    bad = text.replace("[host.cueing.surge]\ngain = 0.0", "[host.cueing.surge]\ngain = -1.0")
    with pytest.raises(ConfigError) as err:
        rig_from_text(bad, "bad.toml")
    assert "host.cueing.surge.gain" in str(err.value)
