"""Rig records compared setting by setting: the differing keys are named, and a file reference
is the same file when its name and bytes are, wherever it lies."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from nlospipe.errors import NlosError
from nlospipe.rig.compare import DATA_SECTIONS, check_same_rig, rig_differences
from nlospipe.rig.config import load_rig

CALIB = Path(__file__).resolve().parents[2] / "calib"


def copied_rig(folder: Path, correlation_bytes: bytes | None = None):
    """small.toml and its correlation file copied to ``folder`` (rigs/ and correlation/ side by side),
    the correlation replaced by ``correlation_bytes`` when given."""
    (folder / "rigs").mkdir(parents=True)
    (folder / "correlation").mkdir()
    shutil.copy(CALIB / "rigs" / "small.toml", folder / "rigs" / "small.toml")
    target = folder / "correlation" / "pmd_correlation_ubc.npz"
    if correlation_bytes is None:
        shutil.copy(CALIB / "correlation" / "pmd_correlation_ubc.npz", target)
    else:
        target.write_bytes(correlation_bytes)
    return load_rig(folder / "rigs" / "small.toml")


def test_a_rig_copied_with_its_files_is_the_same_rig(tmp_path):
    original = load_rig(CALIB / "rigs" / "small.toml").to_dict()
    copy = copied_rig(tmp_path / "workstation").to_dict()
    assert copy["pmd"]["correlation_file"] != original["pmd"]["correlation_file"]  # another absolute path
    assert rig_differences(original, copy) == []
    check_same_rig(original, copy, "the sweep", "the --rig file")
    gone = dict(copy, pmd=dict(copy["pmd"], correlation_file="/elsewhere/lab/pmd_correlation_ubc.npz"))
    assert rig_differences(original, gone) == []  # unreadable here: the name is all there is to compare


def test_a_file_of_other_bytes_or_another_name_differs(tmp_path):
    original = load_rig(CALIB / "rigs" / "small.toml").to_dict()
    edited = copied_rig(tmp_path / "edited", correlation_bytes=b"not the same correlation").to_dict()
    assert rig_differences(original, edited) == [
        f"[pmd] correlation_file: {original['pmd']['correlation_file']!r} against "
        f"{edited['pmd']['correlation_file']!r}"]
    renamed = dict(original, pmd=dict(original["pmd"], correlation_file="/lab/other.npz"))
    assert len(rig_differences(original, renamed)) == 1


def test_the_message_names_each_differing_setting():
    rig = load_rig(CALIB / "rigs" / "small.toml").to_dict()
    other = dict(rig, camera=dict(rig["camera"], width_px=25), sensor=dict(rig["sensor"], adc_bits=14),
                 description="moved the bench", ambient=dict(rig["ambient"], irradiance_w_m2=0.5))
    assert rig_differences(rig, other) == ["[camera] width_px: 24 against 25", "[sensor] adc_bits: 12 against 14"]
    assert rig_differences(rig, other, DATA_SECTIONS)[-1] == "[ambient] irradiance_w_m2: 0.01 against 0.5"
    with pytest.raises(NlosError, match=r"mismatched rig: A and B differ in \[camera\] width_px: 24 against 25; "
                                        r"\[sensor\] adc_bits: 12 against 14; calibrate"):
        check_same_rig(rig, other, "A", "B")
