"""Shared fixtures: the two reference rigs, loaded once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from stewartd.rig.config import load_rig

REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO_ROOT / "config"
RIG_FILES = {"motion-bed": CONFIG_DIR / "motion-bed.toml", "prototype": CONFIG_DIR / "prototype.toml"}


@pytest.fixture(scope="session")
def motion_bed():
    return load_rig(RIG_FILES["motion-bed"])


@pytest.fixture(scope="session")
def prototype():
    return load_rig(RIG_FILES["prototype"])


@pytest.fixture(scope="session", params=sorted(RIG_FILES))
def rig(request):
    """Each reference rig in turn."""
    return load_rig(RIG_FILES[request.param])
