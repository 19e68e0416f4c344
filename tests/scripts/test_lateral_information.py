"""``scripts/lateral_information.py`` on a small-rig capture: the noise estimate, and distances
that are zero for the truth itself and grow as the truth is moved further."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from nlospipe.rig.config import load_rig
from nlospipe.stages.simulate import SceneSettings, write_capture, write_true_calibration

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "lateral_information.py"


def _script():
    spec = importlib.util.spec_from_file_location("lateral_information", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def capture(tmp_path_factory, small_rig_path):
    folder = tmp_path_factory.mktemp("lateral")
    rig = load_rig(small_rig_path)
    capture = write_capture(rig, SceneSettings("letters", 10, 0), folder / "capture.zarr")
    calibration = write_true_calibration(rig, folder / "calib.zarr")
    return Path(capture), Path(calibration), folder


def test_distances_are_zero_for_the_truth_and_full_for_an_empty_volume():
    script = _script()
    forward = lambda v: np.asarray(v, np.float64).ravel()[:50] * np.arange(1, 51)  # noqa: E731
    truth = np.zeros((2, 5, 5), np.float32)
    truth[0, 1:3, 1:3] = 1.0
    data = forward(truth) + 0.1
    head, rows = script.distances(forward, data, truth, [("same", truth), ("empty", np.zeros_like(truth))])
    assert head["sigma2"] > 0 and rows[0]["dchi2_truth_scale"] == pytest.approx(0.0, abs=1e-9)
    assert rows[1]["dchi2_best_scale"] == pytest.approx(head["truth_signal"])  # nothing explains nothing


def test_the_script_on_a_simulated_capture(capture, capsys):
    store, calibration, folder = capture
    out = _script().main([str(store), "--calibration", str(calibration), "--json", str(folder / "out.json")])
    rows = {row["perturbation"]: row for row in out["rows"]}
    assert 0 < out["truth_relative_residual"] < 1
    for axis in ("x", "y"):
        one, two = rows[f"shifted +1 column in {axis}"], rows[f"shifted +2 columns in {axis}"]
        assert 0 < one["dchi2_truth_scale"] < two["dchi2_truth_scale"]
    assert json.loads((folder / "out.json").read_text())["rows"] == out["rows"]
    assert "blurred laterally" in capsys.readouterr().out


def test_a_store_without_a_scene_is_refused(tmp_path):
    script = _script()

    class Imported:  # what an import's store says of itself: no scene to build the truth from
        settings = {"truth": "file.npz"}
        path = tmp_path / "imported.zarr"

    with pytest.raises(SystemExit, match="not a simulated store"):
        script.true_volume(Imported(), None)
