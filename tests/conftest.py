"""Shared fixtures: the two reference rigs, loaded once per session; the hypothesis profile.

Hypothesis runs derandomized by default (profile ``ci``): the suite is deterministic, so a run
that passes here passes in CI, and a failure is the code's, not the draw's. To search with fresh
random examples (and hypothesis's example database), run with ``HYPOTHESIS_PROFILE=explore``,
and add anything it finds as an ``@example``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

from stewartd.rig.loader import load_rig

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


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
