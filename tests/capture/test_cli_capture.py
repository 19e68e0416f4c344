"""``nlospipe capture`` end to end with typer's CliRunner: the contract forms, faults, resume, errors."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from cli_runner import REPO as ROOT
from cli_runner import SMALL_RIG as SMALL
from cli_runner import invoke

from nlospipe.stores.store import open_store


def test_contract_capture_then_resume_then_info(tmp_path):
    out = tmp_path / "run" / "capture.zarr"
    result = invoke("capture", "--device", "sim", "--scene", "letters", "--rig", SMALL, "--frames", "2", "-o", out)
    assert result.exit_code == 0, result.output
    assert "wrote capture store" in result.text and "23 of 23 frequencies" in result.text
    assert "on hardware about" in result.text and "exceeds the shutter limit" in result.text
    store = open_store(out, "capture", verify=True)
    assert store.settings["device"] == "sim" and store.settings["frames"] == 2
    assert store.metadata["exposure_scale"] == pytest.approx(0.192)
    again = invoke("capture", "--device", "sim", "--scene", "letters", "--rig", SMALL, "--frames", "2", "-o", out,
                   "--resume")
    assert again.exit_code == 0 and "already complete; nothing to resume" in again.text
    exists = invoke("capture", "--device", "sim", "--scene", "letters", "--rig", SMALL, "--frames", "2", "-o", out)
    assert exists.exit_code == 1 and "already exists (complete)" in exists.text


def test_fault_then_info_partial_then_resume(tmp_path, rig_files):
    out = tmp_path / "capture.zarr"
    args = ("capture", "--device", "sim", "--rig", rig_files["tiny"], "--frames", "2", "-o", out)
    cut = invoke(*args, "--sim-fault", "usb-disconnect@5x*")
    assert cut.exit_code == 1
    assert "error:" in cut.text and "partial store" in cut.text and "keeps 2 of 5 frequencies" in cut.text
    info = invoke("info", out)
    assert info.exit_code == 0 and "partial" in info.text and "2 of 5 frequency slices written" in info.text
    assert "sessions: 1; the last began" in info.text and "outcome device fault:" in info.text
    assert "checksum not verified: a partial store" in info.text
    plain = invoke(*args)
    assert plain.exit_code == 1 and "continue it with --resume" in plain.text
    resumed = invoke(*args, "--resume")
    assert resumed.exit_code == 0, resumed.output
    assert "3 of 5 frequencies this run" in resumed.text
    assert "complete" in invoke("info", out).text


def test_resume_after_the_rig_file_changed(tmp_path, rig_files):
    """A partial capture resumes when only the rig's description changed, is refused with the
    differing key named when a setting that shapes the data changed, and resumes with the store
    itself as --rig (its rig was recorded when it began)."""
    original = rig_files["tiny"].read_text()
    assert original.count("optical_power_w = 50.0") == 1
    out = tmp_path / "capture.zarr"
    args = ("capture", "--device", "sim", "--frames", "2", "-o", out)
    assert invoke(*args, "--rig", rig_files["tiny"], "--sim-fault", "usb-disconnect@3x*").exit_code == 1
    (tmp_path / "described.toml").write_text(
        "\n".join(line if not line.startswith("description") else 'description = "the bench after lunch"'
                  for line in original.splitlines()))
    moved = invoke(*args, "--rig", tmp_path / "described.toml", "--resume", "--sim-fault", "usb-disconnect@2x*")
    assert "different rig" not in moved.text and "capturing: started" in moved.text, moved.output
    (tmp_path / "brighter.toml").write_text(original.replace("optical_power_w = 50.0", "optical_power_w = 60.0"))
    changed = invoke(*args, "--rig", tmp_path / "brighter.toml", "--resume")
    assert changed.exit_code == 1
    assert "captured with a different rig ([laser] optical_power_w: 50.0 against 60.0)" in changed.text
    resumed = invoke(*args, "--rig", out, "--resume")
    assert resumed.exit_code == 0, resumed.output
    assert open_store(out, "capture", verify=True).record["complete"]


def test_contract_calibration(tmp_path, rig_files):
    out = tmp_path / "calib-capture.zarr"
    result = invoke("capture", "--calibration", "--device", "sim", "--rig", rig_files["tiny"], "--frames", "3",
                    "-o", out)
    assert result.exit_code == 0, result.output
    assert "wrote calibration_capture store" in result.text and "40 delays" in result.text
    store = open_store(out, "calibration_capture", verify=True)
    assert store.array("measurements").shape == (40, 5, 2) and store.has("ambient_intensity")
    assert store.settings["dark_frames"] == 3 and store.settings["calibration"] is True


def _profiles(tmp_path):
    mod = tmp_path / "mod.toml"
    mod.write_text('kind = "modulation"\nport = "/nonexistent/ttyUSB9"\nretries = 0\n')
    cam = tmp_path / "cam.toml"
    cam.write_text('kind = "camera"\nretries = 0\n')
    return mod, cam


def test_contract_usb_without_hardware_fails_clearly(tmp_path):
    mod, cam = _profiles(tmp_path)
    out = tmp_path / "capture.zarr"
    result = invoke("capture", "--device", "usb", "--rig", SMALL, "--frames", "10", "-o", out,
                    "--modulation-profile", mod, "--camera-profile", cam)
    assert result.exit_code == 1
    assert ("no USB backend" in result.text or "no camera with USB id 1209:0001" in result.text
            or "cannot open the modulation unit" in result.text), result.output
    assert not out.exists()


def test_usb_path_runs_the_same_driver_against_the_emulated_backend(tmp_path, rigs, monkeypatch):
    """``--device usb`` code path (usb_devices) with pyusb's find pointed at the emulator and the port at its URL."""
    import usb.core

    from nlospipe.devices.emulators.bench import scene_bench
    from nlospipe.stages.capture import CaptureSettings, run_capture, usb_devices

    rig = rigs["tiny"]
    bench, rendered = scene_bench(rig, "letters")
    real_find = usb.core.find
    monkeypatch.setattr(usb.core, "find", lambda **kw: real_find(**(kw | {"backend": bench.usb_backend})))
    devices = usb_devices(rig, port=bench.serial_url)
    settings = CaptureSettings(frames=2, device="usb", scene="letters")
    result = run_capture(rig, settings, tmp_path / "c.zarr", devices)
    assert result.complete
    store = open_store(tmp_path / "c.zarr", verify=True)
    assert store.metadata["devices"]["kind"] == "usb" and not store.has("truth/depth_m")
    assert store.settings["seed"] is None
    bench.close()


@pytest.mark.parametrize("args, message", [
    (("--device", "gpu"), "--device: 'gpu' is not one of 'sim', 'usb'"),
    (("--device", "sim", "--calibration", "--scene", "letters"), "--scene does not apply"),
    (("--device", "usb", "--sim-fault", "usb-absent"), "--sim-fault needs --device sim"),
    (("--device", "sim", "--scene", "teapot"), "--scene: 'teapot' is not one of 'letters', 'albedo',"),
    (("--device", "sim", "--sim-fault", "meltdown@3"), "bad fault 'meltdown@3'"),
    (("--device", "sim", "--shutter-us", "5000"), "shutter 5000 us is outside"),
    (("--device", "sim", "--frames", "0"), "--frames: 0 is out of range (must be >= 1)"),
    (("--device", "sim", "--dark-frames", "-1"), "--dark-frames: -1 is out of range (must be >= 0)"),
    (("--device", "sim", "--resume", "--overwrite"), "not both"),
    (("--device", "sim", "--duty-cycle", "4"),
     "--duty-cycle: 4.0 is out of range (must be < 1.0; a fraction: 0.03 is 3 %)"),
    (("--device", "sim", "--duty-cycle", "0.05"), "duty cycle 5 % is not below the 4 % limit"),
    (("--device", "sim", "--duty-cycle", "1e-6"), "longer than the camera can be told (71.6 min)"),
])
def test_bad_options(tmp_path, args, message):
    result = invoke("capture", "--rig", SMALL, "-o", tmp_path / "c.zarr", *args)
    assert result.exit_code == 1 and message in result.text, result.output
    assert not (tmp_path / "c.zarr").exists()


def test_capture_does_not_import_the_solver_stack(tmp_path, rig_files):
    code = ("import sys\nfrom nlospipe.cli import app\n"
            f"try:\n    app(['capture', '--device', 'sim', '--rig', {str(rig_files['tiny'])!r}, '--frames', '1', "
            f"'-o', {str(tmp_path / 'c.zarr')!r}])\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "bad = sorted(m for m in sys.modules if m.startswith(('nlospipe.solvers', 'nlospipe.stages.reconstruct', "
            "'nlospipe.forward.assembly', 'nlospipe.reconstruction')))\nprint('HEAVY', bad)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "HEAVY []" in done.stdout


def test_saturation_is_reported_at_capture_and_at_reconstruct(tmp_path):
    """Room light bright enough to saturate about half the pixels: the capture warns and says how
    to avoid it, reconstruct says how many pixels it leaves out, and a capture saturated
    everywhere is refused by reconstruct with the cause (it said 'all zero')."""
    import re

    from capture_helpers import write_rig

    for irradiance in (0.42, 2.0):
        rig = write_rig(tmp_path, f"bright{irradiance}", irradiance_w_m2=irradiance)
        out = tmp_path / f"c{irradiance}.zarr"
        result = invoke("capture", "--device", "sim", "--rig", rig, "--frames", "2", "-o", out)
        assert result.exit_code == 0, result.output
        found = re.search(r"warning: (\d+) of 374 pixels \(([\d.]+) %\) are saturated", result.text)
        assert found and "Shorten --shutter-us" in result.text, result.output
        count = int(found.group(1))
        assert (100 < count < 300) if irradiance < 1 else count == 374  # about half, then all
        assert open_store(out).array("saturated").any(axis=(2, 3)).sum() == count
        calibration = tmp_path / f"C{irradiance}.zarr"
        assert invoke("simulate", "correlation", "--rig", rig, "-o", calibration).exit_code == 0
        result = invoke("reconstruct", out, "--calibration", calibration, "-o", tmp_path / f"v{irradiance}.zarr",
                        "--max-iter", "2", "--irl1-rounds", "1")
        if irradiance < 1:
            assert result.exit_code == 0 and f"{count} of 374 pixels ({found.group(2)} %) are saturated" in result.text
        else:
            assert result.exit_code == 1 and "every pixel of the capture" in result.text, result.output
            assert "all zero" not in result.text


def test_sigterm_stops_a_capture_as_cleanly_as_ctrl_c(tmp_path):
    """SIGTERM (timeout, kill, a scheduler) mid-capture: exit status 143, a partial store whose
    session says so and no lock left (before, the process died on the spot and left its lock)."""
    import signal
    import time

    out = tmp_path / "c.zarr"
    args = [sys.executable, "-m", "nlospipe", "capture", "--device", "sim", "--rig", str(SMALL), "--frames", "3000",
            "-o", str(out)]
    process = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (out / "done").exists():
        time.sleep(0.1)
    time.sleep(1.5)  # some frequencies in
    process.send_signal(signal.SIGTERM)
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 143, output
    text = " ".join(output.split())
    assert "terminated (SIGTERM): the partial store" in text and "continue with the same command and --resume" in text
    store = open_store(out, "capture", allow_partial=True)
    assert not store.record["complete"] and 0 < store.array("done").sum() < 23
    assert store.metadata["sessions"][-1]["outcome"] == "terminated (SIGTERM)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.zarr"]  # no lock beside it


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_stage_whose_batch_worker_dies_stops_as_on_sigterm(tmp_path):
    """Batch runs each stage with NLOSPIPE_PARENT_PID set: when that parent dies (a worker of a batch
    stopped by a signal to the batch process alone), the stage gets SIGTERM and stops cleanly, where
    it ran on as an orphan holding its lock."""
    import signal
    import time

    out = tmp_path / "c.zarr"
    stage = [sys.executable, "-m", "nlospipe", "capture", "--device", "sim", "--rig", str(SMALL), "--frames", "3000",
             "-o", str(out)]
    parent_script = ("import os, subprocess, sys, time\n"
                     "env = dict(os.environ, NLOSPIPE_PARENT_PID=str(os.getpid()))\n"
                     f"child = subprocess.Popen({stage!r}, env=env)\n"
                     "print(child.pid, flush=True)\n"
                     "time.sleep(600)\n")
    parent = subprocess.Popen([sys.executable, "-c", parent_script], cwd=tmp_path, stdout=subprocess.PIPE, text=True)
    child_pid = int(parent.stdout.readline())
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (out / "done").exists():
        time.sleep(0.1)
    time.sleep(1.5)
    parent.send_signal(signal.SIGKILL)  # cannot be caught: only the death signal can tell the child
    parent.wait(timeout=10)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(child_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        os.kill(child_pid, signal.SIGKILL)
        pytest.fail("the stage ran on after its parent died")
    store = open_store(out, "capture", allow_partial=True)
    assert not store.record["complete"] and store.metadata["sessions"][-1]["outcome"] == "terminated (SIGTERM)"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.zarr"]
