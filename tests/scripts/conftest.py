"""Shared by the tests of ``scripts/``: a small-rig capture of the letters with its true calibration."""

from __future__ import annotations

from pathlib import Path

import pytest

from nlospipe.rig.config import load_rig
from nlospipe.stages.simulate import SceneSettings, write_capture, write_true_calibration


@pytest.fixture(scope="module")
def letters_capture(tmp_path_factory, small_rig_path):
    """``(capture, calibration, folder)``: a 10-frame capture of the letters on the small rig and
    its true calibration, in a folder of their own."""
    folder = tmp_path_factory.mktemp("letters-capture")
    rig = load_rig(small_rig_path)
    capture = write_capture(rig, SceneSettings("letters", 10, 0), folder / "capture.zarr")
    calibration = write_true_calibration(rig, folder / "calib.zarr")
    return Path(capture), Path(calibration), folder
