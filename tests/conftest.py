"""Shared fixtures: the rigs shipped in ``calib/rigs``, found relative to this file (not the cwd)."""

from __future__ import annotations

from pathlib import Path

import pytest

from nlospipe.rig.config import load_rig

REPO_ROOT = Path(__file__).resolve().parent.parent
RIGS_DIR = REPO_ROOT / "calib" / "rigs"
SMALL_RIG_PATH = RIGS_DIR / "small.toml"
PAPER_RIG_PATH = RIGS_DIR / "paper.toml"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (the folder holding ``calib/`` and ``nlospipe/``)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def small_rig_path() -> Path:
    return SMALL_RIG_PATH


@pytest.fixture(scope="session")
def paper_rig_path() -> Path:
    return PAPER_RIG_PATH


@pytest.fixture(scope="session")
def small_rig():
    """``calib/rigs/small.toml``: 24 x 18 px, 23 frequencies x 2 phases, 10 cm voxels (frozen, so shared)."""
    return load_rig(SMALL_RIG_PATH)


@pytest.fixture(scope="session")
def paper_rig():
    """``calib/rigs/paper.toml``: the Diffuse Mirrors rig, 165 x 120 px, 221 frequencies x 2 phases."""
    return load_rig(PAPER_RIG_PATH)
