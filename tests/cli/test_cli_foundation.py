"""The ``simulate`` and ``info`` commands end to end on the small rig, with typer's CliRunner."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nlospipe.cli import app
from nlospipe.stores.store import open_store

RIG = Path(__file__).resolve().parents[2] / "calib" / "rigs" / "small.toml"
runner = CliRunner()


def invoke(*args: str):
    result = runner.invoke(app, [str(a) for a in args])
    # rich wraps long messages at the console width: compare on whitespace-normalised text
    result.text = " ".join(result.output.split())
    return result


def simulate_capture(output, *extra):
    return invoke("simulate", "capture", "--rig", RIG, "--scene", "letters", "--frames", "2", "-o", output, *extra)


def test_simulate_capture_then_info(tmp_path):
    out = tmp_path / "tmp" / "capture.zarr"                    # parent folders are created
    result = simulate_capture(out)
    assert result.exit_code == 0, result.output
    assert "wrote capture store" in result.text
    store = open_store(out, "capture", verify=True)
    assert store.settings == {"scene": "letters", "frames": 2, "seed": 0, "ambient": True, "samples_per_voxel": 4}
    assert store.rig["name"] == "small"
    assert store.metadata["noise_model"] == "per-frame" and store.metadata["frames"] == 2
    assert store.array("measurements").shape == (18, 24, 23, 2)
    assert store.array("valid").sum() == 374
    depth = store.array("truth/depth_m")
    np.testing.assert_allclose(np.unique(depth[~np.isnan(depth)]), [1.625, 2.375], atol=1e-6)
    assert store.array("truth/transient").shape == (374, 199)
    info = invoke("info", out)
    assert info.exit_code == 0, info.output
    assert "capture store" in info.text and "schema v1" in info.text and "complete" in info.text
    assert store.id in info.text and "checksum verified" in info.text
    assert "saturated pixels: 0 of 374 valid" in info.text
    gain = store.metadata["gain_e_per_dn"]
    assert len(repr(gain)) > 8 and f"gain_e_per_dn: {gain:.6g} " in info.text  # floats to 6 digits
    quick = invoke("info", "--quick", out)
    assert quick.exit_code == 0 and "checksum not verified" in quick.text


def test_simulate_transient_records_what_it_simulated(tmp_path):
    out = tmp_path / "transient.zarr"
    result = invoke("simulate", "transient", "--rig", RIG, "--scene", "tilted", "--seed", "3", "-o", out)
    assert result.exit_code == 0, result.output
    store = open_store(out, "transient", verify=True)
    # exact and noise-free: no frames, no ambient light, nothing that pretends otherwise
    assert store.settings == {"scene": "tilted", "seed": 3, "samples_per_voxel": 4}
    assert store.metadata["method"] == "exact"
    assert store.metadata["source"] == "simulator (exact, noise-free)"
    np.testing.assert_array_equal(store.array("transient"), store.array("truth/transient"))


def test_info_json_prints_the_record(tmp_path):
    import json

    out = tmp_path / "c.zarr"
    assert invoke("simulate", "correlation", "--rig", RIG, "-o", out).exit_code == 0
    result = runner.invoke(app, ["info", "--json", str(out)])
    assert result.exit_code == 0
    record = json.loads(result.stdout)
    assert record == open_store(out).record


@pytest.mark.parametrize("command, kind, extra", [
    ("calibration", "calibration_capture", ["--frames", "3"]),
    ("transient", "transient", ["--scene", "letters"]),
    ("correlation", "calibration", []),
])
def test_simulate_commands_write_their_kinds(tmp_path, command, kind, extra):
    out = tmp_path / f"{command}.zarr"
    result = invoke("simulate", command, "--rig", RIG, "-o", out, *extra)
    assert result.exit_code == 0, result.output
    assert f"wrote {kind} store" in result.text
    store = open_store(out, kind, verify=True)
    assert store.rig["name"] == "small"
    if kind == "calibration_capture":
        assert store.array("measurements").shape == (199, 23, 2)
        assert store.settings == {"frames": 3, "seed": 0, "ambient": True}
    elif kind == "transient":
        assert store.array("transient").shape == (374, 199) and store.array("transient").sum() > 0
        assert store.array("pixel_index").shape == (374, 2)
    else:
        assert store.array("correlation").shape == (46, 199)
        np.testing.assert_allclose(store.array("time_ns"), 22.44 + 0.33 * np.arange(199))
    assert invoke("info", out).exit_code == 0


def test_rerun_without_overwrite_is_refused_and_keeps_the_store(tmp_path):
    out = tmp_path / "capture.zarr"
    assert simulate_capture(out).exit_code == 0
    first = open_store(out).record
    again = simulate_capture(out, "--seed", "9")
    assert again.exit_code == 1
    assert "already exists" in again.text and "--overwrite" in again.text
    assert "Traceback" not in again.output
    assert open_store(out, verify=True).record == first               # same id, same content
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture.zarr"]


def test_overwrite_replaces_the_store(tmp_path):
    out = tmp_path / "capture.zarr"
    assert simulate_capture(out).exit_code == 0
    first = open_store(out).record
    result = simulate_capture(out, "--seed", "9", "--overwrite")
    assert result.exit_code == 0, result.output
    second = open_store(out, verify=True).record
    assert second["id"] != first["id"] and second["settings"]["seed"] == 9
    assert second["checksum"] != first["checksum"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture.zarr"]


@pytest.mark.parametrize("command", ["capture", "transient"])
def test_unknown_scene_is_named(tmp_path, command):
    out = tmp_path / "x.zarr"
    result = invoke("simulate", command, "--rig", RIG, "--scene", "teapot", "-o", out)
    assert result.exit_code == 1
    assert "--scene: 'teapot' is not one of 'letters', 'albedo'," in result.text
    assert not out.exists()


def test_bad_frames_is_refused(tmp_path):
    result = invoke("simulate", "capture", "--rig", RIG, "--frames", "0", "-o", tmp_path / "x.zarr")
    assert result.exit_code == 1 and "--frames: 0 is out of range (must be >= 1)" in result.text
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["capture", "calibration", "transient", "correlation"])
def test_bad_rig_file_is_named_with_its_key(tmp_path, command):
    rig = tmp_path / "bad.toml"
    rig.write_text(RIG.read_text().replace("width_px = 24", "widht_px = 24"))
    out = tmp_path / "x.zarr"
    result = invoke("simulate", command, "--rig", rig, "-o", out)
    assert result.exit_code == 1
    assert "camera.widht_px" in result.text and "bad.toml" in result.text
    assert "Traceback" not in result.output
    assert not out.exists()


def test_missing_rig_file_is_named(tmp_path):
    result = invoke("simulate", "correlation", "--rig", tmp_path / "none.toml", "-o", tmp_path / "x.zarr")
    assert result.exit_code == 1 and "none.toml" in result.text and "does not exist" in result.text


@pytest.mark.parametrize("make", ["missing", "file", "empty_dir", "plain_zarr"])
def test_info_on_a_non_store_fails(tmp_path, make):
    path = tmp_path / "thing"
    if make == "file":
        path.write_text("hello")
    elif make == "empty_dir":
        path.mkdir()
    elif make == "plain_zarr":
        import zarr

        zarr.open_group(str(path), mode="w")
    result = invoke("info", path)
    assert result.exit_code == 1
    assert result.text.startswith("error:") and "thing" in result.text
    assert "Traceback" not in result.output


def test_info_on_a_damaged_store_fails(tmp_path):
    out = tmp_path / "c.zarr"
    assert invoke("simulate", "correlation", "--rig", RIG, "-o", out).exit_code == 0
    import zarr

    array = zarr.open_array(str(out / "correlation"), mode="r+")
    array[0, 0] = array[0, 0] + 1.0
    result = invoke("info", out)
    assert result.exit_code == 1 and "checksum" in result.text and "does not match" in result.text
    assert invoke("info", "--quick", out).exit_code == 0         # structure is intact


@pytest.mark.parametrize("args", [
    ["--help"], ["simulate", "--help"], ["simulate", "capture", "--help"], ["simulate", "calibration", "--help"],
    ["simulate", "transient", "--help"], ["simulate", "correlation", "--help"], ["info", "--help"],
])
def test_help_of_each_command(args):
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    assert "Usage" in result.text
    if args[-2:-1] in (["capture"], ["calibration"], ["transient"], ["correlation"]):
        assert "--rig" in result.text and "--output" in result.text and "--overwrite" in result.text
    if args == ["simulate", "capture", "--help"]:
        assert "--scene" in result.text and "--frames" in result.text


@pytest.mark.parametrize("args, commands", [([], ["simulate", "info"]),
                                            (["simulate"], ["capture", "calibration", "transient", "correlation"])])
def test_no_arguments_prints_the_help(args, commands):
    result = invoke(*args)
    assert result.exit_code == 2                 # click >= 8.2: no_args_is_help exits with a usage error code
    assert "Usage" in result.text and all(c in result.text for c in commands)


def test_version():
    import nlospipe

    result = invoke("--version")
    assert result.exit_code == 0 and result.text == f"nlospipe {nlospipe.__version__}"
