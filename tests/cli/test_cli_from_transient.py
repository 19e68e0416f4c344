"""The joint path on light transport given as a transient store, end to end with typer's CliRunner:
simulate capture --from-transient -> simulate calibration --rig CAPTURE -> calibrate -> reconstruct."""

from __future__ import annotations

from cli_runner import SMALL_RIG, invoke

from nlospipe.stores.store import open_store

RIG = SMALL_RIG


def test_a_transient_store_goes_through_calibrate_and_the_joint_reconstruction(tmp_path):
    transient, capture = tmp_path / "t.zarr", tmp_path / "c.zarr"
    assert invoke("simulate", "transient", "--rig", RIG, "--scene", "letters", "-o", transient).exit_code == 0
    result = invoke("simulate", "capture", "--from-transient", transient, "--rig", RIG, "--frames", "20", "-o", capture)
    assert result.exit_code == 0, result.output
    assert f"calibrate it with --rig {capture}" in result.text
    sweep, calibration, volume = tmp_path / "sweep.zarr", tmp_path / "cal.zarr", tmp_path / "v.zarr"
    result = invoke("simulate", "calibration", "--rig", capture, "--frames", "100", "-o", sweep)
    assert result.exit_code == 0, result.output
    result = invoke("calibrate", sweep, "--rig", capture, "-o", calibration)
    assert result.exit_code == 0, result.output
    result = invoke("reconstruct", capture, "--calibration", calibration, "-o", volume)
    assert result.exit_code == 0, result.output
    result = invoke("evaluate", volume, "--truth", capture, "--json")
    assert result.exit_code == 0, result.output
    assert open_store(volume, "volume").record["inputs"][0]["id"] == open_store(capture).id


def test_from_transient_refuses_scene_options_and_signal_without_it(tmp_path):
    transient = tmp_path / "t.zarr"
    assert invoke("simulate", "transient", "--rig", RIG, "-o", transient).exit_code == 0
    result = invoke("simulate", "capture", "--from-transient", transient, "--rig", RIG, "--scene", "mirror",
                    "-o", tmp_path / "c.zarr")
    assert result.exit_code != 0 and "do not pass --scene" in result.text and "Traceback" not in result.output
    result = invoke("simulate", "capture", "--rig", RIG, "--signal-electrons", "100", "-o", tmp_path / "c.zarr")
    assert result.exit_code != 0 and "--signal-electrons applies with --from-transient only" in result.text
    result = invoke("simulate", "capture", "--from-transient", tmp_path / "missing.zarr", "--rig", RIG,
                    "-o", tmp_path / "c.zarr")
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert not (tmp_path / "c.zarr").exists()


def test_rig_option_takes_a_store_and_refuses_one_without_a_rig(tmp_path):
    capture = tmp_path / "c.zarr"
    assert invoke("simulate", "capture", "--rig", RIG, "--frames", "2", "-o", capture).exit_code == 0
    result = invoke("simulate", "correlation", "--rig", capture, "-o", tmp_path / "cal.zarr")
    assert result.exit_code == 0, result.output
    assert open_store(tmp_path / "cal.zarr").rig == open_store(capture).rig
    result = invoke("simulate", "correlation", "--rig", tmp_path, "-o", tmp_path / "cal2.zarr")
    assert result.exit_code != 0 and "Traceback" not in result.output
