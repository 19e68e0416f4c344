"""The acquisition loop with the emulated devices: store layout, statistics, faults, resume."""

from __future__ import annotations

import numpy as np
import pytest
from capture_helpers import InterruptAt, run

from nlospipe.devices.errors import DeviceAbsentError, DeviceError, DeviceLimitError
from nlospipe.devices.profiles import ModulationProfile
from nlospipe.forward.taps import TapModel
from nlospipe.rig.geometry import wall_map
from nlospipe.stages.capture import (
    DATA_ARRAYS,
    CaptureInterrupted,
    CaptureSettings,
    average_frames,
    merge_exposures,
    phase_groups,
    plan_capture,
)
from nlospipe.stores.store import open_store


def data_arrays(store):
    return {n: store.array(n) for n in store.array_names() if n in DATA_ARRAYS or n.startswith("truth/")}


def assert_same_data(a, b):
    da, db = data_arrays(open_store(a)), data_arrays(open_store(b))
    assert set(da) == set(db) and "measurements" in da
    for name in da:
        assert np.array_equal(da[name], db[name], equal_nan=True), name


# -- pure pieces --------------------------------------------------------------------------------
def test_phase_groups():
    assert [(g.offset_deg, g.members, g.word()) for g in phase_groups([0.0, 90.0])] == [(0.0, ((0, 0), (1, 1)), 0)]
    groups = phase_groups([0.0, 45.0, 90.0, 135.0])
    assert [(g.offset_deg, g.members) for g in groups] == [(0.0, ((0, 0), (2, 1))), (45.0, ((1, 0), (3, 1)))]
    assert groups[1].word() == 16384 - 2048                    # delay of -1/8 period
    assert [(g.offset_deg, g.members) for g in phase_groups([90.0, 0.0])] == [(0.0, ((1, 0), (0, 1)))]
    assert len(phase_groups([0.0])) == 1 and len(phase_groups([0.0, 180.0])) == 2


def test_average_frames_rejects_a_glitch_and_nothing_else():
    rng = np.random.default_rng(1)
    mask = np.ones((6, 7), bool)
    mean = np.array([1500.0, 1200.0, 1300.0, 1400.0])[:, None, None] * np.ones((4, 6, 7))
    taps = TapModel(24.42, 30.0, 4095)
    false_rejections = 0
    for trial in range(200):
        e = rng.poisson(np.broadcast_to(mean * taps.gain_e_per_dn, (8, 4, 6, 7))) + rng.normal(0, 30, (8, 4, 6, 7))
        sub = np.clip(np.rint(e / taps.gain_e_per_dn), 0, 4095).astype(np.uint16)
        false_rejections += average_frames(sub, mask, 4095, taps.gain_e_per_dn, 30.0, 6.0).rejected
        if trial == 0:
            glitch = sub.copy()
            glitch[3, 0] += 40                                  # one frame's first sub-frame raised by 40 DN
            avg = average_frames(glitch, mask, 4095, taps.gain_e_per_dn, 30.0, 6.0)
            assert (avg.used, avg.rejected) == (7, 1)
            keep = np.delete(sub, 3, axis=0).astype(float)
            assert np.allclose(avg.mean[0], (keep[:, 0] - keep[:, 2]).mean(axis=0))
            assert np.allclose(avg.variance[0], (keep[:, 0] - keep[:, 2]).var(axis=0, ddof=1))
            kept_all = average_frames(glitch, mask, 4095, taps.gain_e_per_dn, 30.0, 0.0)
            assert kept_all.rejected == 0
    assert false_rejections == 0


def test_merge_exposures():
    means = np.array([[[10.0, 10.0]], [[4.0, 2.0]]])            # shutters 1000 and 250 us, 1 x 2 elements
    variances = np.ones_like(means)
    saturated = np.array([[[False, True]], [[False, True]]])
    mean, var, sat, index = merge_exposures(means, variances, saturated, (1000, 250))
    assert mean.tolist() == [[10.0, 8.0]] and var.tolist() == [[1.0, 16.0]]
    assert index.tolist() == [[0, 1]] and sat.tolist() == [[False, True]]


def test_plan_limits_and_hardware_estimate(paper_rig):
    profile = ModulationProfile()
    plan = plan_capture(paper_rig, CaptureSettings(frames=10), profile, 4, 11_111)
    assert plan.shutters_us == (1920,) and plan.frame_periods_us == (193_940,)   # 4 x 1920 us / 3.96 %
    assert plan.hardware_seconds() == pytest.approx(221 * (10 * 0.19394 + 0.01))     # about 7.2 min
    with pytest.raises(DeviceLimitError, match="shutter 2500 us is outside"):
        plan_capture(paper_rig, CaptureSettings(frames=10, shutters_us=(2500,)), profile)
    with pytest.raises(DeviceLimitError, match="duty cycle 4 % is not below"):
        plan_capture(paper_rig, CaptureSettings(frames=10, duty_cycle=0.04), profile)
    with pytest.raises(DeviceLimitError, match="100.5 MHz is outside"):
        plan_capture(paper_rig, CaptureSettings(frames=10), ModulationProfile(frequency_max_mhz=100.0))
    short = plan_capture(paper_rig, CaptureSettings(frames=10, shutters_us=(100,)), profile, 4, 11_111)
    assert short.frame_periods_us == (11_111,)  # the camera's minimum period sets the pace ...
    assert short.duty_cycle == pytest.approx(4 * 100 / 11_111)  # ... and the duty cycle it gives, 3.6 %
    with pytest.raises(DeviceLimitError, match="paces frames 128 minutes apart, longer than the camera can be told"):
        plan_capture(paper_rig, CaptureSettings(frames=10, duty_cycle=1e-6), profile)


# -- the loop -----------------------------------------------------------------------------------
def test_capture_store(rigs, tmp_path):
    rig = rigs["tiny"]
    result, bench = run(rig, tmp_path / "c.zarr", frames=3)
    assert result.complete and result.written_now == 5 and result.retries == 0
    store = open_store(tmp_path / "c.zarr", "capture", verify=True)
    valid = store.array("valid")
    assert np.array_equal(valid, wall_map(rig).valid)
    m = store.array("measurements")
    assert m.shape == (18, 24, 5, 2) and np.all(m[~valid] == 0) and np.abs(m[valid]).max() > 10
    assert not store.array("saturated")[~valid].any()           # the border's junk is masked
    assert store.array("done").all() and store.has("truth/depth_m")
    assert np.allclose(store.array("acquisition/frequency_true_mhz"), rig.settings.pmd.frequencies_mhz, atol=1e-6)
    assert np.isfinite(store.array("acquisition/temperature_c")).all()
    assert store.array("acquisition/frames_used").tolist() == [[3]] * 5
    md = store.metadata
    assert md["devices"]["camera"]["serial"] == "NLSIM0001" and md["devices"]["kind"] == "sim"
    assert md["sessions"][0]["outcome"] == "complete" and md["exposure_scale"] == 1.0
    assert md["shutters_us"] == [1920] and md["duty_cycle"] == pytest.approx(4 * 1920 / 193_940)  # achieved
    report = bench.report()
    assert report["serial_errors"] == [] and report["duty_violations"] == 0 and report["unknown_frequencies_mhz"] == []


def test_capture_agrees_statistically_with_simulate_capture(rigs, tmp_path):
    """Same rig, scene and frames: each measurement differs from ``simulate capture``'s by noise alone."""
    from nlospipe.simulator import rig_sim

    rig, frames = rigs["agree"], 4
    run(rig, tmp_path / "c.zarr", frames=frames)
    captured = open_store(tmp_path / "c.zarr")
    rendered = rig_sim.render_scene(rig, "letters", 0)
    simulated = rig_sim.add_noise(rig, rendered, frames, seed=123)
    rows, cols = rendered.pixel_index.T
    taps = TapModel.from_sensor(rig.settings.sensor)
    model_var = taps.frame_variance_dn2(rendered.signal_e + rendered.ambient_e)[:, None, None]     # (N, 1, 1)
    a = captured.array("measurements")[rows, cols].astype(float)                                  # (N, F, P)
    b = simulated.measurements[rows, cols].astype(float)
    z = (a - b) / np.sqrt(2 * model_var / frames)
    assert abs(z.mean()) < 5 / np.sqrt(z.size) and 0.95 < z.std() < 1.05
    signal = np.abs(b).mean() / np.sqrt(model_var.mean() / frames)
    assert signal > 10                                                 # a real signal, not noise vs noise
    slope = (a * b).sum() / (b * b).sum()
    assert abs(slope - 1) < 0.01
    ratio = captured.array("variance")[rows, cols].mean() / simulated.variance[rows, cols].mean()
    assert 0.97 < ratio < 1.03


@pytest.mark.parametrize("name", ["tiny_harmonic", "tiny"])
def test_calibration_capture_agrees_with_simulate_calibration(rigs, tmp_path, name):
    """Harmonic and measured correlation: the sweep through the phase word matches the simulator's."""
    from nlospipe.simulator import rig_sim

    rig, frames = rigs[name], 20
    result, bench = run(rig, tmp_path / "cal.zarr", frames=frames, calibration=True)
    store = open_store(tmp_path / "cal.zarr", "calibration_capture", verify=True)
    sim = rig_sim.simulate_calibration(rig, frames, seed=5)
    assert np.allclose(store.array("delays_ns"), sim.delays_ns)
    assert store.metadata["patch_rows"] == list(sim.patch[:2]) and store.metadata["patch_cols"] == list(sim.patch[2:])
    assert store.metadata["direct_time_ns"] == pytest.approx(sim.direct_time_ns)
    taps = TapModel.from_sensor(rig.settings.sensor)
    var = taps.frame_variance_dn2(rig.settings.sensor.full_well_e) / (frames * 64)
    # measured table: delay 0 puts the patch's arrivals on the table's first sample, where it drops to
    # zero; the phase word's quantisation (a few ps) moves edge pixels across it, so that delay differs
    inner = slice(1, None) if rig.settings.pmd.correlation == "measured" else slice(None)
    z = (store.array("measurements") - sim.measurements)[inner] / np.sqrt(2 * var)
    assert abs(z.mean()) < 5 / np.sqrt(z.size) and 0.9 < z.std() < 1.1
    assert np.abs(sim.measurements).max() / np.sqrt(var) > 100
    assert np.allclose(store.array("intensity"), sim.intensity, rtol=2e-3)
    if getattr(sim, "ambient_intensity", None) is not None:
        assert np.allclose(store.array("ambient_intensity"), sim.ambient_intensity, rtol=0.02)
    realised = store.array("acquisition/delay_realised_ns")
    period = 1e3 / rig.settings.pmd.frequencies_mhz
    assert np.all(np.abs(realised - sim.delays_ns[:, None]) <= 0.5 * period / 16384 + 1e-9)
    assert bench.report()["duty_violations"] == 0


def test_resume_after_a_disconnect_equals_an_uninterrupted_capture(rigs, tmp_path):
    rig = rigs["tiny"]
    run(rig, tmp_path / "clean.zarr")
    with pytest.raises(DeviceError, match=r"(?s)last fault.*partial store .* keeps 2 of 5 frequencies.*--resume"):
        run(rig, tmp_path / "cut.zarr", faults=["usb-disconnect@7x*"])       # frame 7: third frequency
    partial = open_store(tmp_path / "cut.zarr", allow_partial=True, verify=True)
    assert partial.record["complete"] is False and partial.array("done").tolist() == [True, True, False, False, False]
    assert partial.metadata["sessions"][0]["outcome"].startswith("device fault")
    assert not (tmp_path / "cut.zarr.lock").exists()
    result, _ = run(rig, tmp_path / "cut.zarr", resume=True)
    assert result.written_now == 3
    assert_same_data(tmp_path / "clean.zarr", tmp_path / "cut.zarr")
    store = open_store(tmp_path / "cut.zarr", verify=True)
    assert [s["outcome"] for s in store.metadata["sessions"]][1] == "complete"


def test_ctrl_c_leaves_a_partial_store_and_resume_completes_it(rigs, tmp_path):
    rig = rigs["tiny"]
    run(rig, tmp_path / "clean.zarr")
    with pytest.raises(CaptureInterrupted, match="keeps 3 of 5 frequencies"):
        run(rig, tmp_path / "c.zarr", progress=InterruptAt(4))               # during the fourth frequency
    partial = open_store(tmp_path / "c.zarr", allow_partial=True, verify=True)
    assert partial.array("done").sum() == 3
    assert partial.metadata["sessions"][0]["outcome"] == "interrupted (Ctrl-C)"
    run(rig, tmp_path / "c.zarr", resume=True)
    assert_same_data(tmp_path / "clean.zarr", tmp_path / "c.zarr")


def test_an_interrupted_overwrite_keeps_the_old_store_and_resume_replaces_it(rigs, tmp_path):
    """Regression (issue 11): --overwrite used to delete the old store at its start."""
    rig = rigs["tiny"]
    old, _ = run(rig, tmp_path / "c.zarr", frames=2)
    old_id = open_store(tmp_path / "c.zarr").id
    run(rig, tmp_path / "clean.zarr")
    with pytest.raises(CaptureInterrupted, match=r"(?s)c.zarr.new.*keeps 3 of 5.*same command and --resume in place of "
                                                 r"--overwrite.*previous store .* untouched"):
        run(rig, tmp_path / "c.zarr", overwrite=True, progress=InterruptAt(4))
    kept = open_store(tmp_path / "c.zarr", "capture", verify=True)      # the old capture, whole
    assert kept.id == old_id and kept.settings["frames"] == 2
    staged = open_store(tmp_path / "c.zarr.new", allow_partial=True, verify=True)
    assert staged.array("done").sum() == 3
    result, _ = run(rig, tmp_path / "c.zarr", resume=True)              # continues the replacement
    assert result.written_now == 2 and result.path == tmp_path / "c.zarr"
    assert not (tmp_path / "c.zarr.new").exists() and not (tmp_path / "c.zarr.new.lock").exists()
    assert open_store(tmp_path / "c.zarr", verify=True).id != old_id
    assert_same_data(tmp_path / "clean.zarr", tmp_path / "c.zarr")
    # an uninterrupted overwrite swaps at the end and leaves nothing beside
    run(rig, tmp_path / "c.zarr", frames=2, overwrite=True)
    assert open_store(tmp_path / "c.zarr", verify=True).settings["frames"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.zarr", "clean.zarr"]


def test_overwrite_refuses_while_another_process_writes_the_store(rigs, tmp_path):
    """Review finding: the staged --overwrite took only OUT.new.lock and could swap under a live writer."""
    import subprocess

    from nlospipe.errors import StoreError

    rig = rigs["tiny"]
    run(rig, tmp_path / "c.zarr", frames=2)
    writer = subprocess.Popen(["sleep", "30"])
    try:
        (tmp_path / "c.zarr.lock").write_text(str(writer.pid))
        with pytest.raises(StoreError, match="being written by another process"):
            run(rig, tmp_path / "c.zarr", overwrite=True)
    finally:
        writer.kill()
        writer.wait()
    assert open_store(tmp_path / "c.zarr", verify=True).settings["frames"] == 2
    assert not (tmp_path / "c.zarr.new").exists()


def test_a_complete_but_unswapped_replacement_is_never_thrown_away(rigs, tmp_path):
    """Review finding: a complete OUT.new (swap interrupted) was re-captured over by --overwrite."""
    import shutil

    from nlospipe.errors import OutputExistsError

    rig = rigs["tiny"]
    run(rig, tmp_path / "c.zarr", frames=2)
    run(rig, tmp_path / "new.zarr")
    shutil.copytree(tmp_path / "new.zarr", tmp_path / "c.zarr.new")
    staged_id = open_store(tmp_path / "c.zarr.new").id
    for flags in ({"overwrite": True}, {"resume": True}):
        with pytest.raises(OutputExistsError, match=r"complete capture .* mv "):
            run(rig, tmp_path / "c.zarr", **flags)
    assert open_store(tmp_path / "c.zarr.new").id == staged_id


def test_disk_full_during_a_capture_keeps_a_resumable_partial_store(rigs, tmp_path, monkeypatch):
    """Regression (issue 11): a full disk was a traceback; now it says the partial store is resumable."""
    import errno

    from nlospipe.errors import StoreError
    from nlospipe.stores import inplace

    rig = rigs["tiny"]
    run(rig, tmp_path / "clean.zarr")
    real, calls = inplace.InPlaceStore.commit, [0]

    def commit_until_full(self, index):
        calls[0] += 1
        if calls[0] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, index)

    monkeypatch.setattr(inplace.InPlaceStore, "commit", commit_until_full)
    with pytest.raises(StoreError, match=r"(?s)No space left on device.*keeps 2 of 5 frequencies.*--resume"):
        run(rig, tmp_path / "c.zarr")
    monkeypatch.setattr(inplace.InPlaceStore, "commit", real)
    run(rig, tmp_path / "c.zarr", resume=True)
    assert_same_data(tmp_path / "clean.zarr", tmp_path / "c.zarr")


def test_calibration_resume_equals_an_uninterrupted_sweep(rigs, tmp_path):
    rig = rigs["tiny"]
    run(rig, tmp_path / "clean.zarr", frames=2, calibration=True)
    with pytest.raises(CaptureInterrupted):
        run(rig, tmp_path / "c.zarr", frames=2, calibration=True, progress=InterruptAt(95))
    run(rig, tmp_path / "c.zarr", frames=2, calibration=True, resume=True)
    assert_same_data(tmp_path / "clean.zarr", tmp_path / "c.zarr")


@pytest.mark.parametrize("faults, retries", [
    (["serial-timeout@6x2"], 2), (["short-frame@7"], 1), (["corrupt-header@7"], 1), (["usb-timeout@7"], 1),
    (["usb-disconnect@7"], 1), (["short-frame@2", "corrupt-header@10"], 2),
])
def test_transient_faults_mid_sweep_leave_the_data_unchanged(rigs, tmp_path, faults, retries):
    rig = rigs["tiny"]
    run(rig, tmp_path / "clean.zarr")
    result, bench = run(rig, tmp_path / "f.zarr", faults=faults)
    assert result.complete and result.retries == retries
    assert_same_data(tmp_path / "clean.zarr", tmp_path / "f.zarr")
    assert open_store(tmp_path / "f.zarr").array("acquisition/retries").sum() == retries


def test_persistent_serial_timeout_stops_with_a_partial_store(rigs, tmp_path):
    with pytest.raises(DeviceError, match=r"(?s)did not accept .* after 4 tries.*keeps \d of 5 frequencies"):
        run(rigs["tiny"], tmp_path / "c.zarr", faults=["serial-timeout@12x*"])
    assert open_store(tmp_path / "c.zarr", allow_partial=True).record["complete"] is False


@pytest.mark.parametrize("fault, match", [("usb-absent", "no camera with USB id"),
                                          ("serial-absent", "cannot open the modulation unit")])
def test_device_absent_at_start_writes_nothing(rigs, tmp_path, fault, match):
    with pytest.raises(DeviceAbsentError, match=match):
        run(rigs["tiny"], tmp_path / "c.zarr", faults=[fault])
    assert list(tmp_path.iterdir()) == []


def test_limits_are_checked_before_a_device_is_touched(rigs, tmp_path):
    from nlospipe.stages.capture import run_capture, sim_devices

    settings = CaptureSettings(frames=2, shutters_us=(5000,), device="sim", scene="letters", seed=0)
    devices, rendered = sim_devices(rigs["tiny"], settings)
    bench = devices.bench
    with pytest.raises(DeviceLimitError, match="shutter 5000 us"):
        run_capture(rigs["tiny"], settings, tmp_path / "c.zarr", devices, rendered=rendered)
    assert bench.camera.discoveries == 0 and bench.unit.opens == 0 and not (tmp_path / "c.zarr").exists()


def test_outlier_frames_are_rejected(rigs, tmp_path):
    rig, frames = rigs["tiny"], 6
    run(rig, tmp_path / "clean.zarr", frames=frames)
    run(rig, tmp_path / "glitch.zarr", frames=frames, faults=["outlier-frame@14"])        # frequency 2, frame 2
    run(rig, tmp_path / "kept.zarr", frames=frames, faults=["outlier-frame@14"], outlier_sigma=0.0)
    clean, glitch, kept = (open_store(tmp_path / n) for n in ("clean.zarr", "glitch.zarr", "kept.zarr"))
    assert open_store(tmp_path / "clean.zarr").array("acquisition/frames_rejected").sum() == 0
    assert glitch.array("acquisition/frames_rejected")[:, 0].tolist() == [0, 0, 1, 0, 0]
    valid = clean.array("valid")

    def error(s):
        return np.abs(s.array("measurements")[valid][:, 2, 0] - clean.array("measurements")[valid][:, 2, 0])

    assert error(kept).mean() == pytest.approx(400 / frames, rel=0.05)     # the glitch, had it been kept
    assert error(glitch).mean() < 0.3 * 400 / frames
    assert np.array_equal(glitch.array("measurements")[:, :, 3], clean.array("measurements")[:, :, 3])


def test_dark_frames_are_recorded_and_subtracted(rigs, tmp_path):
    rig = rigs["tiny"]
    run(rig, tmp_path / "plain.zarr")
    run(rig, tmp_path / "dark.zarr", dark_frames=4)
    plain, dark = open_store(tmp_path / "plain.zarr"), open_store(tmp_path / "dark.zarr", verify=True)
    valid = dark.array("valid")
    d = dark.array("dark/measurements")
    assert np.allclose(dark.array("measurements") + d, plain.array("measurements"), atol=1e-3)
    from nlospipe.forward.radiometry import ambient_electrons, vignetting

    expected = (ambient_electrons(rig) * vignetting(rig) / rig.settings.sensor.conversion_gain_e_per_dn)[valid]
    level = dark.array("dark/intensity")[valid]
    assert np.allclose(level.mean(axis=(1, 2)), expected, rtol=0.05)
    assert abs(d[valid].mean()) < 1.0 and np.all(dark.array("dark/intensity")[~valid] == 0)


def test_hdr_uses_the_longest_unsaturated_shutter(rigs, tmp_path):
    rig = rigs["dim_well"]                                        # taps saturate at 1920 us, not at 480 us
    run(rig, tmp_path / "hdr.zarr", frames=2, shutters_us=(1920, 480))
    run(rig, tmp_path / "long.zarr", frames=2, shutters_us=(1920,))
    run(rig, tmp_path / "short.zarr", frames=2, shutters_us=(480,))
    hdr, long_, short = (open_store(tmp_path / n) for n in ("hdr.zarr", "long.zarr", "short.zarr"))
    index = hdr.array("hdr/shutter_index")
    valid = hdr.array("valid")
    sat_long = long_.array("saturated")
    assert sat_long[valid].mean() > 0.1 and (index[valid] == 0).any()
    assert np.array_equal(index[valid] == 1, sat_long[valid] & ~short.array("saturated")[valid])
    m = hdr.array("measurements")
    assert np.allclose(m[index == 1], 4 * short.array("measurements")[index == 1])
    from_long = (index == 0) & valid[..., None, None]
    assert np.array_equal(m[from_long], long_.array("measurements")[from_long])
    assert not hdr.array("saturated")[index == 1].any()


def test_four_phases_use_two_phase_steps(rigs, tmp_path):
    from nlospipe.simulator import rig_sim

    rig, frames = rigs["four_phases"], 4
    run(rig, tmp_path / "c.zarr", frames=frames)
    store = open_store(tmp_path / "c.zarr")
    assert store.array("acquisition/phase_word")[0].tolist() == [0, 14336, 0, 14336]
    rendered = rig_sim.render_scene(rig, "letters", 0)
    simulated = rig_sim.add_noise(rig, rendered, frames, seed=9)
    rows, cols = rendered.pixel_index.T
    taps = TapModel.from_sensor(rig.settings.sensor)
    sd = np.sqrt(2 * taps.frame_variance_dn2(rendered.signal_e + rendered.ambient_e)[:, None] / frames)
    for phase in (0, 1, 2, 3):       # 45 and 135 deg come from the delayed source (binned transient: close)
        z = (store.array("measurements")[rows, cols, :, phase] - simulated.measurements[rows, cols, :, phase]) / sd
        assert abs(z.mean()) < 0.1 and 0.9 < z.std() < 1.15, phase


def test_resume_refuses_other_settings_and_is_a_no_op_when_complete(rigs, tmp_path):
    from nlospipe.errors import OutputExistsError, SettingsError
    from nlospipe.stages.capture import preflight

    rig = rigs["tiny"]
    run(rig, tmp_path / "c.zarr", frames=2)
    with pytest.raises(OutputExistsError, match="already exists \\(complete\\)"):
        run(rig, tmp_path / "c.zarr", frames=2)
    result, _ = run(rig, tmp_path / "c.zarr", frames=2, resume=True)
    assert result.note == "already complete; nothing to resume" and result.written_now == 0
    with pytest.raises(SettingsError, match="captured with frames = 2, this command asks for 3"):
        preflight(rig, CaptureSettings(frames=3, device="sim", scene="letters", seed=0, ambient=True,
                                       samples_per_voxel=4), tmp_path / "c.zarr", resume=True)
    with pytest.raises(SettingsError, match="different rig"):
        preflight(rigs["agree"], CaptureSettings(frames=2, device="sim", scene="letters", seed=0, ambient=True,
                                                 samples_per_voxel=4), tmp_path / "c.zarr", resume=True)


def test_overwrite_refuses_a_store_of_another_kind_before_a_device_is_touched(rigs, tmp_path):
    """A calibration sweep aimed, with --overwrite, at the path of a scene capture does not replace
    the capture: refused in the preflight, no device opened, the capture unchanged."""
    from nlospipe.errors import StoreError

    rig = rigs["tiny"]
    run(rig, tmp_path / "c.zarr", frames=2)
    old = open_store(tmp_path / "c.zarr").record
    with pytest.raises(StoreError, match="holds a capture store, and this command writes a calibration_capture"):
        run(rig, tmp_path / "c.zarr", frames=2, overwrite=True, calibration=True)
    assert open_store(tmp_path / "c.zarr", verify=True).record == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.zarr"]


def test_emulated_patch_unwraps_phase_word_delays(rigs):
    from nlospipe.devices.emulators.sources import CalibrationSource
    from nlospipe.devices.modulation import phase_word, phase_word_delay_ns

    source = CalibrationSource(rigs["tiny"], 1920.0)
    f = 120.0
    for requested in (source._sweep_ns[0], source._sweep_ns[25], source._sweep_ns[-1]):
        realised = phase_word_delay_ns(phase_word(f, requested), f)             # in [0, 8.33) ns
        assert abs(source.unwrapped_delay_ns(f, realised) - requested) <= 0.5 * (1e3 / f) / 16384 + 1e-9
    odd = phase_word_delay_ns(phase_word(f, source._sweep_ns[3] + 0.1), f)   # matches no sweep delay
    arrival = source.patch.direct_centre_ns + source.unwrapped_delay_ns(f, odd)
    start = rigs["tiny"].settings.pmd.time_ns[0] - 0.165
    assert start <= arrival < start + 1e3 / f
