"""Install extras: a rig PC with a hardware board needs neither numba (the SIL plant's JIT, and
the compiled forward kinematics of the ``fast`` extra, without which the numpy one serves) nor
matplotlib (plots). Their absence is simulated by an import hook that refuses them in a
fresh interpreter (this machine has both installed, for the dev extra)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from tests.conftest import REPO_ROOT

BLOCK = textwrap.dedent('''
    import sys

    class _NotInstalled:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("numba", "matplotlib"):
                raise ModuleNotFoundError(f"No module named {name!r}", name=name.split(".")[0])

    sys.meta_path.insert(0, _NotInstalled())
''')


def _run(code: str, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK + textwrap.dedent(code), *args],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)


def test_a_hardware_board_daemon_imports_neither_numba_nor_matplotlib():
    p = _run('''
        import numpy as np

        import hal.registry as registry
        from hal.base import Board

        class StandIn(Board):  # a board on its own clock, as a serial or CAN board is
            name = "stand-in"

            def _read(self):
                return 0.0, np.zeros(self.channels)

            def _write(self, valve_v, dump_open):
                pass

        registry.BACKENDS["stand-in"] = ("__main__", "StandIn")
        import stewartd.cli.daemon  # noqa: F401
        import stewartd.runtime.daemon  # noqa: F401
        from stewartd.rig.loader import load_rig
        from stewartd.runtime.assembly import assemble

        asm = assemble(load_rig("config/prototype.toml"), "stand-in")
        asm.loop.cycle()
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("numba", "matplotlib", "hal"))
        print(f"compiled={asm.compiled}", " ".join(loaded))
    ''')
    assert p.returncode == 0, p.stderr
    compiled, *loaded = p.stdout.split()
    assert compiled == "compiled=False"  # the numpy forward kinematics, without the fast extra
    assert "numba" not in loaded and "matplotlib" not in loaded, loaded
    assert "hal.sil" not in loaded and "hal.base" in loaded  # the hook did not stop the rest


def test_asking_for_the_sil_backend_without_numba_names_the_extra(tmp_path):
    p = _run('''
        from stewartd.cli.daemon import main
        sys.exit(main(["--config", "config/motion-bed.toml", "--socket", sys.argv[1],
                       "--clock", "lockstep", "--backend", "sil"]))
    ''', str(tmp_path / "s.sock"))
    assert p.returncode == 1, p.stderr
    last = p.stderr.strip().splitlines()[-1]  # one line, no traceback
    assert last.startswith("stewartd: cannot start: HAL backend 'sil' needs numba"), p.stderr
    assert "pip install 'stewartd[sil]'" in last and "Traceback" not in p.stderr


def test_a_plot_without_matplotlib_names_the_extra(tmp_path):
    p = _run('''
        import numpy as np
        from stewartd.studies.metrics import plot_tracking
        t = np.linspace(0, 1, 10)
        plot_tracking(sys.argv[1], t, {"roll": t}, {"roll": t}, {"roll": "deg"}, "a run")
    ''', str(tmp_path / "x.png"))
    assert p.returncode != 0
    assert "pip install 'stewartd[plots]'" in p.stderr and "matplotlib" in p.stderr, p.stderr
