"""Fixtures for the capture tests: rig variants of calib/rigs/small.toml (see capture_helpers)."""

from __future__ import annotations

import pytest
from capture_helpers import write_rig

from nlospipe.rig.config import load_rig


@pytest.fixture(scope="session")
def rig_files(tmp_path_factory):
    """Rig variants of small.toml with a 1.92 ms integration time, so the default shutter (the unit's
    1920 us maximum) is the rig's exposure (emulated light scale 1), and a 50 W laser, so the hidden
    scene's signal stands well above the noise of a few frames. ``tiny``: 5 frequencies, 40 time bins."""
    folder = tmp_path_factory.mktemp("rigs")
    base = dict(integration_time_ms=1.92, optical_power_w=50.0)
    fast = base | dict(frequency_step_mhz=27.5)
    return {
        "agree": write_rig(folder, "agree", **base),
        "tiny": write_rig(folder, "tiny", **fast, time_bins=40),
        "tiny_harmonic": write_rig(folder, "tiny_harmonic", **fast, time_bins=40, correlation="harmonic"),
        "four_phases": write_rig(folder, "four_phases", **fast, correlation="harmonic",
                                 phases_deg=[0.0, 45.0, 90.0, 135.0]),
        "dim_well": write_rig(folder, "dim_well", **fast, full_well_e=5000.0),
    }


@pytest.fixture(scope="session")
def rigs(rig_files):
    return {name: load_rig(path) for name, path in rig_files.items()}
