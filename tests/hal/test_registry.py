"""The backend registry (hal/registry.py): names to board classes, imported on demand, and the
promise that numba stays out of the daemon's import path unless the SIL backend is chosen."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import hal.registry
from hal.base import BoardState, HALError
from hal.registry import (
    BackendNotFound,
    BackendUnavailable,
    board_class,
    known_backends,
    open_board,
)
from hal.sil.board import SilBoard

REPO_ROOT = Path(__file__).resolve().parents[2]

BASE_IMPORTS = ("hal, hal.base, hal.registry, stewartd.rig.config, stewartd.rig.kinematics, "
                "stewartd.rig.dynamics")


def numba_loaded_after(imports: str) -> bool:
    """Import ``imports`` in a fresh interpreter and say whether numba got loaded."""
    out = subprocess.run([sys.executable, "-c", f"import sys, {imports}; "
                          "print('numba' in sys.modules)"],
                         cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return {"True": True, "False": False}[out.stdout.strip()]


def test_sil_is_a_known_backend():
    assert "sil" in known_backends()
    assert known_backends() == sorted(known_backends())


def test_board_class_of_sil_is_the_sil_board():
    assert board_class("sil") is SilBoard


def test_open_board_returns_a_configured_inactive_board(motion_bed):
    board = open_board("sil", motion_bed, seed=3)
    try:
        assert isinstance(board, SilBoard)
        assert board.state is BoardState.INACTIVE
        assert board.rig is motion_bed
        assert board.read().volts.shape == (motion_bed.channel_layout.count,)
    finally:
        board.close()


def test_unknown_backend_raises_backend_not_found_naming_it_and_the_known_ones(motion_bed):
    with pytest.raises(BackendNotFound) as err:
        board_class("no-such-board")
    message = str(err.value)
    assert "no-such-board" in message
    assert "sil" in message
    assert isinstance(err.value, LookupError)
    assert isinstance(err.value, HALError)
    with pytest.raises(BackendNotFound):
        open_board("no-such-board", motion_bed)


def test_backend_that_cannot_import_raises_backend_unavailable(monkeypatch, motion_bed):
    monkeypatch.setitem(hal.registry.BACKENDS, "broken", ("hal.no_such_module", "X"))
    with pytest.raises(BackendUnavailable) as err:
        board_class("broken")
    assert "broken" in str(err.value)
    assert isinstance(err.value, ImportError)
    assert isinstance(err.value, HALError)
    assert isinstance(err.value.__cause__, ImportError)  # the original failure is kept
    with pytest.raises(BackendUnavailable):
        open_board("broken", motion_bed)
    # A broken backend breaks only itself.
    assert "broken" in known_backends()
    assert board_class("sil") is SilBoard


def test_core_imports_do_not_load_numba():
    assert numba_loaded_after(BASE_IMPORTS) is False


def test_importing_the_sil_backend_loads_numba():
    # The control for the test above: the check can see numba when it is there.
    assert numba_loaded_after(BASE_IMPORTS + ", hal.sil") is True
