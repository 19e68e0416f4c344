"""``calibrate``, ``prefactor`` and ``simulate target`` end to end on the small rig, with typer's CliRunner."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nlospipe.cli import app
from nlospipe.stores.store import open_store

RIGS = Path(__file__).resolve().parents[2] / "calib" / "rigs"
SMALL, PAPER = RIGS / "small.toml", RIGS / "paper.toml"
runner = CliRunner()


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    result.text = " ".join(result.output.split())
    return result


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    assert invoke("simulate", "calibration", "--rig", SMALL, "--frames", "500",
                  "-o", root / "sweep.zarr").exit_code == 0
    assert invoke("simulate", "capture", "--rig", SMALL, "--frames", "10", "-o", root / "capture.zarr").exit_code == 0
    return root


def test_calibrate_prints_the_condition_number_and_the_spectrum(run):
    result = invoke("calibrate", run / "sweep.zarr", "--rig", SMALL, "-o", run / "calib.zarr")
    assert result.exit_code == 0, result.output
    assert "condition number" in result.text and "singular spectrum: s1=" in result.text
    assert "wrote calibration store" in result.text and "0 rejected rows" in result.text
    store = open_store(run / "calib.zarr", "calibration", verify=True)
    assert store.settings["model"] == "measured"
    harmonic = invoke("calibrate", run / "sweep.zarr", "--rig", SMALL, "-o", run / "calib-h.zarr",
                      "--model", "harmonic")
    assert harmonic.exit_code == 0, harmonic.output
    h = open_store(run / "calib-h.zarr")
    np.testing.assert_array_equal(h.array("correlation"), h.array("correlation_harmonic"))


@pytest.mark.parametrize("method, extra", [("tikhonov", []), ("lin2014", []), ("heide2013", ["--iterations", "10"])])
def test_prefactor_each_method(run, method, extra):
    if not (run / "calib.zarr").exists():
        invoke("calibrate", run / "sweep.zarr", "--rig", SMALL, "-o", run / "calib.zarr")
    out = run / f"t-{method}.zarr"
    result = invoke("prefactor", run / "capture.zarr", "--calibration", run / "calib.zarr", "-o", out,
                    "--method", method, *extra)
    assert result.exit_code == 0, result.output
    assert f"wrote transient store {out}" in result.text and "relative residual" in result.text
    if method == "heide2013":
        assert ("stopped at its iteration limit" in result.text
                and "stopped at its limit of 10 iterations" in result.text)
    store = open_store(out, "transient", verify=True)
    assert store.metadata["method"] == method and store.array("transient").shape == (374, 199)
    assert invoke("info", "--quick", out).exit_code == 0


def test_contract_form_with_the_exact_correlation(run):
    assert invoke("simulate", "correlation", "--rig", SMALL, "-o", run / "exact.zarr").exit_code == 0
    result = invoke("prefactor", run / "capture.zarr", "--calibration", run / "exact.zarr", "-o", run / "t.zarr",
                    "--method", "tikhonov", "--tikhonov-rule", "discrepancy")
    assert result.exit_code == 0, result.output
    assert open_store(run / "t.zarr").metadata["solver"]["rule"] == "discrepancy"


def test_geometry_from_synthetic_target_images(run):
    result = invoke("simulate", "target", "--rig", SMALL, "--rows", "4", "--cols", "5", "--fill", "0.7",
                    "-o", run / "target")
    assert result.exit_code == 0, result.output
    assert "no spot image" in result.text
    result = invoke("calibrate", run / "sweep.zarr", "--rig", SMALL, "-o", run / "calib-geo.zarr",
                    "--geometry", run / "target" / "geometry.toml")
    assert result.exit_code == 0, result.output
    assert "reprojection error: RMS" in result.text
    store = open_store(run / "calib-geo.zarr", "calibration")
    assert store.array("wall_points").shape == (18, 24, 3) and store.has("laser_spot")


def test_clear_errors_for_bad_input(run, tmp_path):
    cases = [
        (("calibrate", run / "capture.zarr", "--rig", SMALL, "-o", tmp_path / "c.zarr"),
         "is a 'capture' store, but a 'calibration_capture' store is needed"),
        (("calibrate", run / "sweep.zarr", "--rig", PAPER, "-o", tmp_path / "c.zarr"), "mismatched rig"),
        (("calibrate", run / "sweep.zarr", "--rig", SMALL, "-o", tmp_path / "c.zarr", "--model", "spline"),
         "--model: 'spline' is not one of 'measured', 'harmonic'"),
        (("calibrate", run / "sweep.zarr", "--rig", SMALL, "-o", tmp_path / "c.zarr", "--saturation-limit", "80"),
         "--saturation-limit: 80.0 is out of range (must be <= 1.0; a fraction of full scale: 0.8 is 80 %)"),
        (("prefactor", run / "capture.zarr", "--calibration", run / "sweep.zarr", "-o", tmp_path / "t.zarr",
          "--kaiser-beta", "-1"), "--kaiser-beta: -1.0 is out of range (must be >= 0.0)"),
        (("calibrate", run / "sweep.zarr", "--rig", SMALL, "-o", tmp_path / "c.zarr", "--ambient-dn", "1e6"),
         "--ambient-dn 1e+06 DN is not below the A + B level the sweep saw with the laser on"),
        (("calibrate", run / "sweep.zarr", "--rig", SMALL, "-o", tmp_path / "c.zarr", "--geometry",
          tmp_path / "none.toml"), "geometry file"),
        (("calibrate", run / "sweep.zarr", "--rig", SMALL, "-o", tmp_path / "c.zarr", "--geometry",
          tmp_path / "points.toml"), "names 'pts.npz', which does not exist"),
        (("prefactor", run / "capture.zarr", "--calibration", tmp_path / "none.zarr", "-o", tmp_path / "t.zarr"),
         "does not exist"),
        (("prefactor", run / "capture.zarr", "--calibration", run / "sweep.zarr", "-o", tmp_path / "t.zarr"),
         "is a 'calibration_capture' store, but a 'calibration' store is needed"),
        (("prefactor", run / "sweep.zarr", "--calibration", run / "sweep.zarr", "-o", tmp_path / "t.zarr"),
         "is a 'calibration_capture' store, but a 'capture' store is needed"),
        (("prefactor", run / "capture.zarr", "--calibration", run / "sweep.zarr", "-o", tmp_path / "t.zarr",
          "--method", "fft"), "--method: 'fft' is not one of 'heide2013', 'lin2014', 'tikhonov'"),
        (("prefactor", run / "capture.zarr", "--calibration", run / "sweep.zarr", "-o", tmp_path / "t.zarr",
          "--huber", "0"), "--huber: 0.0 is out of range (must be > 0.0)"),
        (("prefactor", run / "capture.zarr", "--calibration", run / "sweep.zarr", "-o", run / "capture.zarr"),
         "is this command's input"),
        (("prefactor", run / "capture.zarr", "--calibration", run / "sweep.zarr", "-o", run / "capture.zarr",
          "--overwrite"), "is this command's input"),
    ]
    (tmp_path / "points.toml").write_text('[measured]\nwall_points = "pts.npz"\n')
    for args, message in cases:
        result = invoke(*args)
        assert result.exit_code == 1, (args, result.output)
        assert message in result.text, (args, result.text)
        assert "singular spectrum" not in result.text, args  # refused before C is estimated
    result = invoke("prefactor", run / "capture.zarr", "-o", tmp_path / "t.zarr")     # --calibration is required
    assert result.exit_code == 2 and "Missing option '--calibration'" in result.text
    invoke("simulate", "correlation", "--rig", PAPER, "-o", tmp_path / "paper.zarr")
    result = invoke("prefactor", run / "capture.zarr", "--calibration", tmp_path / "paper.zarr",
                    "-o", tmp_path / "t.zarr")
    assert result.exit_code == 1 and "mismatched rig" in result.text


def test_calibrate_on_a_workstation_with_a_copy_of_the_rig(run, tmp_path):
    """The rig file copied to another machine, beside a copy of its correlation file, is the rig the
    sweep was captured with (its recorded absolute path differs); a copy with another correlation
    is refused, naming the setting."""
    import shutil

    for folder in ("rigs", "correlation"):
        (tmp_path / "same" / folder).mkdir(parents=True)
    shutil.copy(SMALL, tmp_path / "same" / "rigs" / "small.toml")
    shutil.copy(RIGS.parent / "correlation" / "pmd_correlation_ubc.npz", tmp_path / "same" / "correlation")
    result = invoke("calibrate", run / "sweep.zarr", "--rig", tmp_path / "same" / "rigs" / "small.toml",
                    "-o", tmp_path / "c.zarr")
    assert result.exit_code == 0, result.output
    (tmp_path / "same" / "correlation" / "pmd_correlation_ubc.npz").write_bytes(b"another correlation")
    result = invoke("calibrate", run / "sweep.zarr", "--rig", tmp_path / "same" / "rigs" / "small.toml",
                    "-o", tmp_path / "c2.zarr")
    assert result.exit_code == 1 and "differ in [pmd] correlation_file:" in result.text, result.output


def test_an_interrupted_simulate_target_leaves_the_folder_as_it_was(tmp_path, monkeypatch):
    """simulate target --overwrite stopped before its files are complete: the folder keeps every
    old file byte for byte and no hidden folder (it wrote its images straight into the folder)."""
    import nlospipe.stages.target_images as target_module

    folder = tmp_path / "target"
    args = ("simulate", "target", "--rig", SMALL, "--rows", "4", "--cols", "5", "--fill", "0.7", "-o", folder)
    assert invoke(*args).exit_code == 0
    before = {p.name: p.read_bytes() for p in folder.iterdir()}

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(target_module.np, "savez", stop)  # truth.npz comes after the images
    result = invoke(*args, "--seed", "3", "--overwrite")
    assert result.exit_code == 130, result.output
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
