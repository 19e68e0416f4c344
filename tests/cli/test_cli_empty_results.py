"""Results that would look fine and are empty (issue 11 item 1): exposure, signal-free captures,
nothing detected."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_runner import SMALL_RIG, invoke

from nlospipe.stores.store import create_store, open_store

RIG = SMALL_RIG


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    folder = tmp_path_factory.mktemp("empty")
    for scene in ("letters", "empty"):
        assert invoke("simulate", "capture", "--rig", RIG, "--scene", scene, "--frames", "10",
                      "-o", folder / f"{scene}.zarr").exit_code == 0
    assert invoke("capture", "--rig", RIG, "--device", "sim", "--frames", "10",
                  "-o", folder / "device.zarr").exit_code == 0
    assert invoke("simulate", "correlation", "--rig", RIG, "-o", folder / "cal.zarr").exit_code == 0
    return folder


def test_a_device_capture_at_a_shorter_shutter_is_scaled_to_the_rig_exposure(tmp_path):
    """Regression: capture --device sim records at 0.192 of the rig's 10 ms, and its volume was 0.192x.
    A 50 W laser makes the signal stand above the noise of 20 frames, so the two data sets compare."""
    from dataclasses import replace

    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    text = RIG.read_text().replace("optical_power_w = 0.75", "optical_power_w = 50.0").replace(
        '"../correlation/', f'"{RIG.parent.parent / "correlation"}/')
    rig = tmp_path / "bright.toml"
    rig.write_text(text)
    assert invoke("capture", "--rig", rig, "--device", "sim", "--frames", "20",
                  "-o", tmp_path / "d.zarr").exit_code == 0
    assert invoke("simulate", "capture", "--rig", rig, "--frames", "20", "-o", tmp_path / "s.zarr").exit_code == 0
    assert invoke("simulate", "correlation", "--rig", rig, "-o", tmp_path / "cal.zarr").exit_code == 0
    settings = replace(ReconstructSettings(), whiten=0.0)
    device = load_problem(tmp_path / "d.zarr", tmp_path / "cal.zarr", settings)
    simulated = load_problem(tmp_path / "s.zarr", tmp_path / "cal.zarr", settings)
    assert device.info["exposure_scale"] == pytest.approx(0.192)
    assert "exposure_scale" not in simulated.info
    a, b = device.data.astype(np.float64), simulated.data.astype(np.float64)
    assert (a * b).sum() / (b * b).sum() == pytest.approx(1.0, abs=0.1)   # same scene, same units


def test_a_signal_free_capture_is_warned_about_by_prefactor_and_reconstruct(made, tmp_path):
    for scene, warned in (("empty", True), ("letters", False)):
        for args in (("prefactor", made / f"{scene}.zarr", "--calibration", made / "cal.zarr",
                      "-o", tmp_path / f"t-{scene}.zarr"),
                     ("reconstruct", made / f"{scene}.zarr", "--calibration", made / "cal.zarr",
                      "-o", tmp_path / f"v-{scene}.zarr", "--max-iter", "2", "--irl1-rounds", "1")):
            result = invoke(*args)
            assert result.exit_code == 0, result.output
            assert ("hardly above its noise" in result.text) is warned, (scene, args[0])


def test_nothing_detected_gives_no_depth_metrics_and_says_so(made, tmp_path):
    letters = open_store(made / "letters.zarr")
    grid = letters.metadata["grid"]
    shape = tuple(grid["shape_zyx"])
    zero = tmp_path / "zero.zarr"
    empty = np.zeros(0)
    with create_store(zero, "volume", rig=letters.rig, settings={}, metadata={"grid": grid}) as out:
        out.put("volume", np.zeros(shape, np.float32))
        for name in ("objective", "primal_residual", "dual_residual", "seconds"):
            out.put(name, empty)
    result = invoke("evaluate", zero, "--truth", made / "letters.zarr")
    assert result.exit_code == 0 and "no column reaches the detection threshold" in result.text
    result = invoke("evaluate", zero, "--truth", made / "letters.zarr", "--json")
    metrics = json.loads(result.stdout)  # stdout holds the JSON alone; the warning goes to stderr, not away
    assert "no column reaches the detection threshold" in result.stderr
    assert metrics["detected_columns"] == 0 and metrics["recall_10cm"] == 0
    for key in ("depth_median_m", "depth_mean_m", "within_15cm", "within_5cm", "depth_p90_m"):
        assert metrics[key] is None, key
    result = invoke("render", zero, "-o", tmp_path / "fig")
    assert result.exit_code == 0 and "nothing" in result.text.lower()


def test_evaluate_refuses_the_truth_of_another_rig(made, tmp_path):
    """Regression (issue 11 item 8): evaluate scored a volume against any truth of the same grid."""
    import shutil

    import zarr

    from nlospipe.stores.store import RECORD_KEY

    volume = tmp_path / "v.zarr"
    assert invoke("reconstruct", made / "letters.zarr", "--calibration", made / "cal.zarr", "-o", volume,
                  "--max-iter", "2", "--irl1-rounds", "1").exit_code == 0
    other = tmp_path / "other.zarr"
    shutil.copytree(made / "letters.zarr", other)
    group = zarr.open_group(str(other), mode="r+")
    record = dict(group.attrs[RECORD_KEY])
    record["rig"] = record["rig"] | {"camera": record["rig"]["camera"] | {"position": [0.9, 0.0, 2.0]}}
    group.attrs[RECORD_KEY] = record
    result = invoke("evaluate", volume, "--truth", other)
    assert result.exit_code == 1 and "another rig" in result.text and "[camera]" in result.text
    assert invoke("evaluate", volume, "--truth", made / "letters.zarr").exit_code == 0
