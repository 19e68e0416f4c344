"""Store-level calibrate and prefactor on the small rig: layouts, masking, rejection, geometry, errors."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import zarr

from nlospipe.errors import NlosError, StoreError
from nlospipe.forward.correlation import true_correlation_matrix
from nlospipe.solvers.istep.heide2013 import Heide2013Settings
from nlospipe.stages.calibrate import CalibrateSettings, calibrate
from nlospipe.stages.prefactor import PrefactorSettings, prefactor
from nlospipe.stages.simulate import (
    SceneSettings,
    write_calibration_capture,
    write_capture,
    write_true_calibration,
    write_true_transient,
)
from nlospipe.stages.target_images import TargetImageSettings, write_target_images
from nlospipe.stores.store import open_store

FAST_HEIDE = PrefactorSettings("heide2013", heide=Heide2013Settings(iterations=10))


class Notes:
    def __init__(self):
        self.lines = []

    def task(self, *args, **kwargs):
        from nlospipe.progress import QUIET
        return QUIET.task(*args, **kwargs)

    def note(self, message):
        self.lines.append(message)

    @property
    def text(self):
        return "\n".join(self.lines)


@pytest.fixture(scope="module")
def stores(tmp_path_factory, small_rig):
    root = tmp_path_factory.mktemp("stages")
    paths = {
        "sweep": write_calibration_capture(small_rig, 500, 0, root / "sweep.zarr"),
        "capture": write_capture(small_rig, SceneSettings("letters", 10), root / "capture.zarr"),
        "exact": write_true_calibration(small_rig, root / "exact.zarr"),
        "true_transient": write_true_transient(small_rig, SceneSettings("letters", 1, ambient=False),
                                               root / "true.zarr"),
    }
    calibrate(paths["sweep"], root / "calib.zarr", small_rig)
    paths["calib"] = root / "calib.zarr"
    paths["root"] = root
    return paths


class EditedStore:
    """A copy of a store to edit as a writer would have written it: ``with`` it, change arrays, and on
    exit its record's checksums are recomputed (the stages verify every array they read)."""

    def __init__(self, src, dst):
        shutil.copytree(src, dst)
        self.path = dst
        self.group = zarr.open_group(str(dst), mode="r+")

    def __getitem__(self, name):
        return self.group[name]

    def __setitem__(self, name, value):
        self.group[name] = value

    def __delitem__(self, name):
        del self.group[name]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        from nlospipe.stores.store import RECORD_KEY, Store, combined_checksum

        record = dict(self.group.attrs[RECORD_KEY])
        digests = Store(self.path, record, self.group).array_digests()
        record["checksum"] = combined_checksum(digests)
        record["array_checksums"] = {name: "sha256:" + d.hex() for name, d in sorted(digests.items())}
        self.group.attrs[RECORD_KEY] = record


def copy_store(src, dst):
    """A copy of ``src`` at ``dst`` to edit inside ``with`` (:class:`EditedStore`)."""
    return EditedStore(src, dst)


def test_calibrate_writes_c_spectrum_and_fit(stores, small_rig):
    store = open_store(stores["calib"], "calibration", verify=True)
    c = store.array("correlation")
    assert c.shape == (46, 199) and c.dtype == np.float32
    meta = store.metadata
    assert meta["model"] == "measured" and meta["rejected_rows"] == []
    assert meta["ambient_source"].startswith("laser-off")
    s = store.array("singular_values")
    assert meta["condition_number"] == pytest.approx(s[0] / s[-1])
    assert store.array("harmonic_coefficients").shape == (23, 2, 9)
    assert [ref["kind"] for ref in store.record["inputs"]] == ["calibration_capture"]
    err = np.linalg.norm(c - true_correlation_matrix(small_rig)) / np.linalg.norm(true_correlation_matrix(small_rig))
    assert err < 0.03          # 2.1 %: the small rig's 8 x 8 patch spans 35 cm of wall, +-0.5 ns of direct time


def test_calibrate_rejects_saturated_rows_and_fills_them(stores, small_rig, tmp_path):
    with copy_store(stores["sweep"], tmp_path / "sat.zarr") as group:
        sat = group["saturated_fraction"][...]
        sat[:, 11, 0] = 0.2                           # 65 MHz at 0 deg
        group["saturated_fraction"][...] = sat
        intensity = group["intensity"][...]
        intensity[:, 4, 1] *= 1.5                     # 30 MHz at 90 deg: taps above 0.8 of full scale
        group["intensity"][...] = intensity
    notes = Notes()
    calibrate(tmp_path / "sat.zarr", tmp_path / "c.zarr", small_rig, progress=notes)
    store = open_store(tmp_path / "c.zarr", "calibration")
    rejected = store.array("rejected")
    assert np.flatnonzero(rejected).tolist() == [9, 22]
    assert "rejected 2 of 46 calibration rows" in notes.text and "65 MHz / 0 deg" in notes.text
    c, truth = store.array("correlation"), true_correlation_matrix(small_rig)
    assert np.all(np.isfinite(c))
    for row in (9, 22):                           # filled from the harmonic fit, neighbours 5 MHz away
        assert np.linalg.norm(c[row] - truth[row]) / np.linalg.norm(truth[row]) < 0.3


def test_calibrate_without_a_laser_off_reading_uses_the_rig_model(stores, small_rig, tmp_path):
    group = copy_store(stores["sweep"], tmp_path / "noamb.zarr")
    del group["ambient_intensity"]
    notes = Notes()
    calibrate(tmp_path / "noamb.zarr", tmp_path / "c.zarr", small_rig, progress=notes)
    assert "no laser-off reading" in notes.text
    a = open_store(tmp_path / "c.zarr").array("correlation")
    b = open_store(stores["calib"]).array("correlation")
    assert np.linalg.norm(a - b) / np.linalg.norm(b) < 0.01


def test_calibrate_refuses_another_rig(stores, paper_rig, tmp_path):
    with pytest.raises(NlosError, match=r"mismatched rig: .* differ in \[camera\] "):
        calibrate(stores["sweep"], tmp_path / "c.zarr", paper_rig)
    with pytest.raises(StoreError, match="is a 'capture' store, but a 'calibration_capture' store is needed"):
        calibrate(stores["capture"], tmp_path / "c.zarr", paper_rig)
    with pytest.raises(NlosError, match="saturation_limit"):
        CalibrateSettings(saturation_limit=1.5)


def test_a_sweep_that_reaches_no_time_bin_is_refused(stores, small_rig, tmp_path):
    """A delay offset that moves the whole sweep outside C's time window would give an all-zero C
    (prefactor then writes a zero transient, reconstruct fails): refused, naming both ranges and
    --time-offset, and nothing is written."""
    with pytest.raises(NlosError, match=r"reaches none of the rig's \d+ time bins \(the sweep covers .* ns, the "
                                        r"rig's C .* ns\), so C would be all zero; check --time-offset"):
        calibrate(stores["sweep"], tmp_path / "c.zarr", small_rig, CalibrateSettings(time_offset_ns=1e9))
    assert not (tmp_path / "c.zarr").exists()


def test_prefactor_output_has_the_layout_of_simulate_transient(stores):
    out = prefactor(stores["capture"], stores["root"] / "tik.zarr", stores["calib"], PrefactorSettings("tikhonov"))
    got = open_store(out["output"], "transient", verify=True)
    ref = open_store(stores["true_transient"], "transient")
    capture = open_store(stores["capture"])
    for name in ("transient", "time_ns", "wall_points", "wall_normals", "pixel_index", "truth/transient",
                 "truth/depth_m", "truth/albedo", "truth/coverage", "truth/occupancy"):
        a, b = got.array(name), ref.array(name)
        assert a.shape == b.shape and a.dtype == b.dtype, name
    for name in ("time_ns", "wall_points", "wall_normals", "pixel_index"):
        np.testing.assert_allclose(got.array(name), ref.array(name), err_msg=name)
    np.testing.assert_array_equal(got.array("truth/transient"), capture.array("truth/transient"))
    np.testing.assert_array_equal(got.array("pixel_index"), np.argwhere(capture.array("valid")))
    assert [r["kind"] for r in got.record["inputs"]] == ["capture", "calibration"]
    assert got.metadata["grid"] == capture.metadata["grid"] and got.metadata["geometry"] == "rig"
    assert np.all(np.isfinite(got.array("transient"))) and not got.array("masked").any()


@pytest.mark.parametrize("settings", [PrefactorSettings("tikhonov"), PrefactorSettings("lin2014"), FAST_HEIDE],
                         ids=lambda s: s.method)
def test_saturated_and_non_finite_pixels_are_masked_never_nan(stores, tmp_path, settings):
    with copy_store(stores["capture"], tmp_path / "bad.zarr") as group:
        h = group["measurements"][...]
        saturated = group["saturated"][...]
        saturated[5, 7, 3, 0] = True
        h[9, 10, 0, 1] = np.nan
        h[10, 4, 22, 0] = np.inf
        group["measurements"][...] = h
        group["saturated"][...] = saturated
    notes = Notes()
    summary = prefactor(tmp_path / "bad.zarr", tmp_path / "t.zarr", stores["calib"], settings, progress=notes)
    store = open_store(tmp_path / "t.zarr", "transient")
    transient, masked, index = store.array("transient"), store.array("masked"), store.array("pixel_index")
    bad = {(5, 7), (9, 10), (10, 4)}
    assert {tuple(p) for p in index[masked]} == bad and summary["masked_pixels"] == 3
    assert np.all(transient[masked] == 0) and np.all(np.isfinite(transient))
    assert store.metadata["masked_reasons"] == {"saturated": 1, "not finite": 2}
    assert sorted(map(tuple, store.metadata["masked_pixel_index"])) == sorted(bad)
    assert "masked 3 of 374 pixels" in notes.text


def test_all_pixels_masked_is_an_error(stores, tmp_path):
    with copy_store(stores["capture"], tmp_path / "bad.zarr") as group:
        group["saturated"][...] = np.ones(group["saturated"].shape, bool)
    with pytest.raises(NlosError, match="no usable pixel"):
        prefactor(tmp_path / "bad.zarr", tmp_path / "t.zarr", stores["calib"], PrefactorSettings("tikhonov"))


def test_prefactor_reports_non_convergence(stores, tmp_path):
    notes = Notes()
    settings = PrefactorSettings("heide2013", heide=Heide2013Settings(iterations=2, tol=1e-8))
    summary = prefactor(stores["capture"], tmp_path / "t.zarr", stores["calib"], settings, progress=notes)
    assert summary["converged"] is False and "stopped at its limit of 2 iterations" in notes.text
    assert open_store(tmp_path / "t.zarr").metadata["converged"] is False


def test_prefactor_takes_the_calibrated_wall_geometry(stores, small_rig, tmp_path):
    files = write_target_images(small_rig, tmp_path / "target", TargetImageSettings(rows=4, cols=5, fill=0.7))
    calibrate(stores["sweep"], tmp_path / "calib.zarr", small_rig, geometry_path=files["geometry"])
    calib = open_store(tmp_path / "calib.zarr", "calibration")
    assert calib.metadata["geometry"]["method"] == "target images"
    prefactor(stores["capture"], tmp_path / "t.zarr", tmp_path / "calib.zarr", PrefactorSettings("lin2014"))
    store = open_store(tmp_path / "t.zarr")
    index = store.array("pixel_index")
    assert store.metadata["geometry"] == "calibration"
    np.testing.assert_array_equal(store.array("wall_points"), calib.array("wall_points")[index[:, 0], index[:, 1]])
    truth = np.load(files["truth"])["points"][index[:, 0], index[:, 1]]
    assert np.median(np.linalg.norm(store.array("wall_points") - truth, axis=1)) < 3e-3


def test_prefactor_input_errors(stores, paper_rig, tmp_path):
    paper_calib = write_true_calibration(paper_rig, tmp_path / "paper.zarr")
    with pytest.raises(NlosError, match=r"mismatched rig: the capture .* differ in \[camera\] "):
        prefactor(stores["capture"], tmp_path / "t.zarr", paper_calib, PrefactorSettings("tikhonov"))
    with pytest.raises(StoreError, match="is a 'calibration_capture' store, but a 'calibration' store"):
        prefactor(stores["capture"], tmp_path / "t.zarr", stores["sweep"], PrefactorSettings("tikhonov"))
    with pytest.raises(StoreError, match="is a 'transient' store, but a 'capture' store"):
        prefactor(stores["true_transient"], tmp_path / "t.zarr", stores["calib"], PrefactorSettings("tikhonov"))
    with pytest.raises(NlosError, match="needs --calibration"):
        prefactor(stores["capture"], tmp_path / "t.zarr", None)
    with pytest.raises(StoreError, match="does not exist"):
        prefactor(stores["capture"], tmp_path / "t.zarr", tmp_path / "nothere.zarr")
    with pytest.raises(NlosError, match="method: 'fourier' is not one of 'heide2013', 'lin2014', 'tikhonov'"):
        PrefactorSettings("fourier")


def test_prefactor_with_the_exact_c_recovers_noise_free_transients(stores, small_rig, tmp_path):
    capture = write_capture(small_rig, SceneSettings("letters", 1_000_000), tmp_path / "clean.zarr")
    from scipy.ndimage import gaussian_filter1d

    for settings, limit in ((PrefactorSettings("tikhonov"), 0.25), (FAST_HEIDE, 0.25)):
        prefactor(capture, tmp_path / f"{settings.method}.zarr", stores["exact"], settings)
        store = open_store(tmp_path / f"{settings.method}.zarr")
        est, truth = store.array("transient"), store.array("truth/transient")
        sigma = 2.5 / 2.3548 / 0.33                # compare at the resolution of the laser pulse
        a, b = gaussian_filter1d(est, sigma, axis=1), gaussian_filter1d(truth, sigma, axis=1)
        assert np.linalg.norm(a - b) / np.linalg.norm(b) < limit, settings.method


@pytest.mark.parametrize("settings", [PrefactorSettings("tikhonov"), PrefactorSettings("lin2014"), FAST_HEIDE],
                         ids=lambda s: s.method)
def test_prefactor_stores_its_time_response(stores, settings):
    """``resolution`` (T, T): column t is what the method recovers from one arrival in bin t."""
    out = prefactor(stores["capture"], stores["root"] / f"resp-{settings.method}.zarr", stores["calib"], settings)
    store = open_store(out["output"], "transient", verify=True)
    a = store.array("resolution")
    t = store.array("time_ns").size
    assert a.shape == (t, t) and np.all(np.isfinite(a))
    # each impulse comes back near its own bin: the response peaks within a few bins of the diagonal
    # for the bins where C has signal (the middle half of the window)
    middle = np.arange(t // 4, 3 * t // 4)
    peaks = np.abs(a[:, middle]).argmax(axis=0)
    assert np.median(np.abs(peaks - middle)) <= 2, settings.method
    # the probes do not change what the method reports about the real pixels
    assert store.array("transient").shape[0] == open_store(stores["capture"]).array("valid").sum()
    # a linear method also gives its noise gain R R^T (symmetric, positive semi-definite); heide2013 none
    assert store.has("noise_gain") == (settings.method != "heide2013")
    if store.has("noise_gain"):
        n = store.array("noise_gain")
        np.testing.assert_allclose(n, n.T, atol=1e-12 * np.abs(n).max())
        assert np.linalg.eigvalsh(n).min() > -1e-9 * np.abs(n).max()


def test_tikhonov_time_response_is_its_filter(stores):
    """For Tikhonov the probed response equals ``V diag(s^2 / (s^2 + lambda^2)) V^T`` exactly."""
    out = prefactor(stores["capture"], stores["root"] / "resp-exact.zarr", stores["calib"],
                    PrefactorSettings("tikhonov", tikhonov_lambda=0.05))
    a = open_store(out["output"]).array("resolution")
    c = open_store(stores["calib"]).array("correlation").astype(np.float64)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    lam = 0.05 * s[0]
    expected = (vt.T * (s**2 / (s**2 + lam**2))) @ vt
    np.testing.assert_allclose(a, expected, atol=1e-8 * np.abs(expected).max())
    u_filter = (vt.T * (s / (s**2 + lam**2)) ** 2) @ vt            # R R^T = V diag(s^2 / (s^2 + lambda^2)^2) V^T
    np.testing.assert_allclose(open_store(out["output"]).array("noise_gain"), u_filter,
                               atol=1e-8 * np.abs(u_filter).max())


def test_zero_signal_writes_no_time_response(stores, tmp_path):
    """With nothing to recover heide2013 returns zeros; no response is stored and reconstruct falls back."""
    with copy_store(stores["capture"], tmp_path / "dark.zarr") as group:
        group["measurements"][...] = np.zeros(group["measurements"].shape, np.float32)
    out = prefactor(tmp_path / "dark.zarr", tmp_path / "dark-t.zarr", stores["calib"], FAST_HEIDE)
    store = open_store(out["output"])
    assert not store.has("resolution") and not np.any(store.array("transient"))


def test_an_all_zero_sweep_is_refused(stores, small_rig, tmp_path):
    with copy_store(stores["sweep"], tmp_path / "zero.zarr") as group:
        group["measurements"][...] = np.zeros(group["measurements"].shape, np.float32)
    with pytest.raises(NlosError, match="all zero: the sweep saw no modulated light"):
        calibrate(tmp_path / "zero.zarr", tmp_path / "c.zarr", small_rig)
    assert not (tmp_path / "c.zarr").exists()


def test_reconstruct_and_prefactor_pair_a_capture_alike(stores, small_rig, tmp_path):
    """One loader (reconstruction/inputs.py): reconstruct takes the calibrated wall map as prefactor does,
    and refuses a calibration whose phases differ from the capture's, as prefactor does."""
    from nlospipe.reconstruction.inputs import read_capture_inputs
    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    files = write_target_images(small_rig, tmp_path / "target", TargetImageSettings(rows=4, cols=5, fill=0.7))
    calibrate(stores["sweep"], tmp_path / "calib.zarr", small_rig, geometry_path=files["geometry"])
    capture, calib = open_store(stores["capture"]), open_store(tmp_path / "calib.zarr", "calibration")
    paired = read_capture_inputs(capture, calib)
    assert paired.geometry_source == "calibration"
    rows, cols = paired.pixel_index[:, 0], paired.pixel_index[:, 1]
    np.testing.assert_array_equal(paired.wall_points, calib.array("wall_points")[rows, cols])
    problem = load_problem(stores["capture"], tmp_path / "calib.zarr", ReconstructSettings(voxel_size_m=0.1))
    assert problem.info["geometry"] == "calibration"
    assert read_capture_inputs(capture, calib, "rig").geometry_source == "rig"
    nominal = load_problem(stores["capture"], stores["calib"], ReconstructSettings(voxel_size_m=0.1))
    assert nominal.info["geometry"] == "rig"

    with EditedStore(stores["calib"], tmp_path / "phases.zarr") as edited:
        edited["phases_deg"] = edited["phases_deg"][...] + 45.0
    for run in (lambda: load_problem(stores["capture"], tmp_path / "phases.zarr", ReconstructSettings()),
                lambda: prefactor(stores["capture"], tmp_path / "t.zarr", tmp_path / "phases.zarr",
                                  PrefactorSettings("tikhonov"))):
        with pytest.raises(NlosError, match="mismatched phases between the capture and the calibration"):
            run()
