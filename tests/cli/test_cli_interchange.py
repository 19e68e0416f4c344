"""``nlospipe import tal`` and ``export tal`` end to end with typer's CliRunner."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nlospipe.cli import app
from nlospipe.formats.tal import TalCapture, read_tal, write_tal
from nlospipe.forward.radiometry import vignetting
from nlospipe.grid import C_LIGHT_M_PER_NS
from nlospipe.rig.config import rig_from_dict
from nlospipe.rig.geometry import volume_grid, wall_map
from nlospipe.stores.store import create_store, open_store

REPO = Path(__file__).resolve().parents[2]
RIG = REPO / "calib" / "rigs" / "small.toml"
VALIDATION = REPO.parent / "shared" / "validation"
runner = CliRunner()

SX, SY, BINS, DT, SPACING = 6, 4, 60, 0.01, 0.05
SENSOR, LASER, SPOT = np.array([1.0, 0.0, 2.0]), np.array([1.1, 0.0, 2.0]), np.array([-0.5, 0.0, 0.0])
VOLUME = "-0.6,-0.3,1.0,0.2,0.3,1.8"
# m: the window (24.1-26.5 ns of total path, with the bounces to and from the wall) holds paths through
# VOLUME (23.6-28.5 ns)
T_START = 2.4


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    result.text = " ".join(result.output.split())
    return result


def grid_points(z_noise=0.0, seed=0):
    ix, iy = np.meshgrid(np.arange(SX), np.arange(SY), indexing="ij")
    z = z_noise * np.random.default_rng(seed).standard_normal(ix.shape)
    return np.stack([-0.3 + SPACING * ix, -0.1 + SPACING * iy, z], axis=-1).reshape(-1, 3)


def tal_file(path, *, points=None, flag=False, seed=1, **change):
    """A small synthetic capture (random non-negative H), written with write_tal."""
    points = grid_points() if points is None else points
    fields = dict(H=np.random.default_rng(seed).random((BINS, len(points))).astype(np.float32), grid_shape=(SX, SY),
                  sensor_points=points, sensor_normals=np.broadcast_to([0, 0, 1.0], points.shape).copy(),
                  sensor_origin=SENSOR, laser_origin=LASER, laser_spot=SPOT, laser_normal=np.array([0, 0, 1.0]),
                  t_start_m=T_START, delta_t_m=DT, accounts_first_last=flag, scene_info="scene: cubes\n") | change
    return write_tal(path, TalCapture(**fields))


def import_tal(src, out, *extra):
    return invoke("import", "tal", src, "-o", out, f"--volume={VOLUME}", "--voxel-size", "0.1", *extra)


def moments(store):
    """Per-sample total and mean total path time (ns) of a transient store, in store order."""
    values = store.array("transient").astype(np.float64)
    total = values.sum(axis=1)
    return total, values @ store.array("time_ns") / total


def test_import_records_the_file_rig_and_the_pixel_layout(tmp_path):
    src = tal_file(tmp_path / "cubes.hdf5")
    out = tmp_path / "t.zarr"
    result = import_tal(src, out)
    assert result.exit_code == 0, result.output
    step_ns = DT / C_LIGHT_M_PER_NS
    assert "wrote transient store" in result.text and "(scene cubes)" in result.text
    assert f"{SX * SY} wall points ({SX} x {SY} grid)" in result.text and f"bins of {step_ns:.4f} ns" in result.text
    store = open_store(out, "transient", verify=True)
    rig = rig_from_dict(store.rig)
    s = rig.settings
    np.testing.assert_allclose(s.camera.position, SENSOR)
    np.testing.assert_allclose(s.camera.look_at, grid_points().mean(axis=0), atol=1e-12)
    assert (s.camera.width_px, s.camera.height_px, s.camera.vignetting) == (SX, SY, False)
    np.testing.assert_allclose((s.laser.origin, s.laser.spot), (LASER, SPOT))
    np.testing.assert_allclose(s.wall.normal, [0, 0, 1], atol=1e-12)
    assert s.laser.pulse_fwhm_ns == pytest.approx(step_ns) and s.pmd.correlation == "harmonic"
    np.testing.assert_array_equal(store.array("time_ns"), s.pmd.time_ns)
    assert s.pmd.time_step_ns == pytest.approx(step_ns)
    np.testing.assert_array_equal(vignetting(rig), 1.0)
    meta = store.metadata
    assert ((meta["method"], meta["source"], meta["native_delta_t_m"], meta["t_start_m"])
            == ("exact", "tal", DT, T_START))
    assert meta["t_accounts_first_and_last_bounces"] is False and meta["source_file"] == str(src.resolve())
    assert meta["scene_info"] == "scene: cubes\n" and meta["grid"] == volume_grid(rig).to_dict()
    # pixels in row-major order; column = x index, row 0 = the top (largest y), as the nominal camera sees it
    index = store.array("pixel_index")
    assert np.array_equal(index, np.argwhere(np.ones((SY, SX), bool)))
    points = grid_points().reshape(SX, SY, 3)
    np.testing.assert_array_equal(store.array("wall_points"), points[index[:, 1], SY - 1 - index[:, 0]])
    nominal = wall_map(rig).points
    assert np.all(np.diff(nominal[..., 0], axis=1) > 0) and np.all(np.diff(nominal[..., 1], axis=0) < 0)
    # the nominal footprint is the grid spacing: reconstruct's auto binning puts 2 x 2 points in a 10 cm patch
    from nlospipe.forward.wall_patches import auto_bin, pixel_footprint_m

    assert pixel_footprint_m(rig) == pytest.approx(SPACING, rel=1e-6) and auto_bin(rig, 0.1) == 2
    # the mass of every point survives the shift onto the common axis
    original = read_tal(src)
    total, _ = moments(store)
    flat = index[:, 1] * SY + (SY - 1 - index[:, 0])
    np.testing.assert_allclose(total, original.H.sum(axis=0, dtype=np.float64)[flat], rtol=1e-6)


def test_import_refuses_an_existing_output_unless_overwrite(tmp_path):
    src, out = tal_file(tmp_path / "a.hdf5"), tmp_path / "t.zarr"
    assert import_tal(src, out).exit_code == 0
    again = import_tal(src, out)
    assert again.exit_code == 1 and "already exists; pass --overwrite" in again.text
    assert import_tal(src, out, "--overwrite", "--time-step-ns", "0.1").exit_code == 0
    store = open_store(out)
    assert store.array("time_ns")[1] - store.array("time_ns")[0] == pytest.approx(0.1)
    assert store.metadata["time_resolution_ns"] == pytest.approx(0.1)


@pytest.mark.parametrize("args, message", [
    (["--volume=1,2,3", "--voxel-size", "0.1"], "expected 6 numbers"),
    (["--volume=0,0,0,1,1,x", "--voxel-size", "0.1"], "expected 6 numbers"),
    (["--volume=0,0,2,1,1,1", "--voxel-size", "0.1"], "maximum must exceed the minimum"),
    ([f"--volume={VOLUME}", "--voxel-size", "0.1", "--time-step-ns", "0.01"], "finer than the file's bins"),
    (["--volume=-0.6,-0.3,-1.5,0.2,0.3,-0.5", "--voxel-size", "0.1"], "lies behind the wall"),
    ([f"--volume={VOLUME}", "--voxel-size", "0.1", "--time-step-ns", "0"], "must be a positive number of ns"),
    ([f"--volume={VOLUME}", "--voxel-size", "0.1", "--time-step-ns", "-1"], "must be a positive number of ns"),
    ([f"--volume={VOLUME}", "--voxel-size", "0.1", "--time-step-ns", "1000"], "coarser than the 50 ns"),
])
def test_import_refuses_bad_options(tmp_path, args, message):
    src = tal_file(tmp_path / "a.hdf5")
    result = invoke("import", "tal", src, "-o", tmp_path / "t.zarr", *args)
    assert result.exit_code == 1 and message in result.text, result.output
    assert not (tmp_path / "t.zarr").exists()


def test_import_refuses_bad_files(tmp_path):
    two = tmp_path / "two.hdf5"
    tal_file(two)
    import h5py

    with h5py.File(two, "a") as f:
        del f["laser_grid_xyz"], f["laser_grid_normals"]
        f["laser_grid_xyz"] = np.array([SPOT, SPOT + 0.1])
        f["laser_grid_normals"] = np.array([[0, 0, 1.0]] * 2)
    result = import_tal(two, tmp_path / "t.zarr")
    assert result.exit_code == 1 and "has 2 laser points; nlospipe models one laser spot" in result.text
    text = tmp_path / "x.hdf5"
    text.write_text("hello")
    result = import_tal(text, tmp_path / "t.zarr")
    assert result.exit_code == 1 and "is not an HDF5 file" in result.text
    bumpy = tal_file(tmp_path / "bumpy.hdf5", points=grid_points(z_noise=0.03))
    result = import_tal(bumpy, tmp_path / "t.zarr")
    assert result.exit_code == 1 and "the sensor points are not on one plane" in result.text
    tilt = np.radians(10.0)
    tilted = tal_file(tmp_path / "tilted.hdf5", laser_normal=np.array([np.sin(tilt), 0.0, np.cos(tilt)]))
    result = import_tal(tilted, tmp_path / "t.zarr")
    assert result.exit_code == 1 and "the laser spot's normal is 10.0 deg from the wall's" in result.text
    assert not (tmp_path / "t.zarr").exists()


def test_flat_list_capture_imports_as_one_row(tmp_path):
    src = tal_file(tmp_path / "list.hdf5", grid_shape=None)
    out = tmp_path / "t.zarr"
    result = import_tal(src, out)
    assert result.exit_code == 0, result.output
    assert "a list (T_Si" in result.text
    store = open_store(out)
    assert (store.rig["camera"]["width_px"], store.rig["camera"]["height_px"]) == (SX * SY, 1)
    np.testing.assert_array_equal(store.array("pixel_index"), np.stack([np.zeros(SX * SY), np.arange(SX * SY)], 1))
    np.testing.assert_array_equal(store.array("wall_points"), grid_points())
    assert invoke("export", "tal", out, "-o", tmp_path / "list.back.hdf5").exit_code == 0
    back = read_tal(tmp_path / "list.back.hdf5")
    assert back.grid_shape is None                      # a list goes back as a list, in its order
    np.testing.assert_array_equal(back.sensor_points, grid_points())
    np.testing.assert_allclose(back.H.sum(axis=0), read_tal(src).H.sum(axis=0), rtol=1e-5)
    # reconstruct leaves a list's points unbinned (consecutive indices need not be neighbours)
    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    assert load_problem(out, None, ReconstructSettings(voxel_size_m=0.2)).info["pixel_bin"] == 1
    assert load_problem(out, None, ReconstructSettings(voxel_size_m=0.2, pixel_bin=2)).info["pixel_bin"] == 2


@pytest.mark.parametrize("flag", [False, True])
def test_export_then_import_keeps_every_point(tmp_path, flag):
    src = tal_file(tmp_path / "a.hdf5", flag=flag)
    first, exported, second = tmp_path / "1.zarr", tmp_path / "e.hdf5", tmp_path / "2.zarr"
    assert import_tal(src, first).exit_code == 0
    result = invoke("export", "tal", first, "-o", exported)
    assert result.exit_code == 0, result.output
    assert f"{SX * SY} wall points (T_Sx_Sy)" in result.text and "bins of 0.01 m" in result.text
    back = read_tal(exported)
    original = read_tal(src)
    assert back.grid_shape == (SX, SY) and back.accounts_first_last is False and back.delta_t_m == DT
    np.testing.assert_array_equal(back.sensor_points, original.sensor_points)   # the file's order again
    np.testing.assert_allclose(back.H.sum(axis=0), original.H.sum(axis=0), rtol=1e-5)
    assert import_tal(exported, second).exit_code == 0
    a, b = open_store(first), open_store(second)
    np.testing.assert_array_equal(b.array("wall_points"), a.array("wall_points"))
    np.testing.assert_array_equal(b.array("pixel_index"), a.array("pixel_index"))
    (total_a, mean_a), (total_b, mean_b) = moments(a), moments(b)
    np.testing.assert_allclose(total_b, total_a, rtol=1e-6)
    np.testing.assert_allclose(mean_b, mean_a, rtol=0, atol=1e-5)    # ns; exact up to float32 storage
    again = invoke("export", "tal", first, "-o", exported)
    assert again.exit_code == 1 and "already exists; pass --overwrite" in again.text
    assert invoke("export", "tal", first, "-o", exported, "--overwrite").exit_code == 0


def test_export_of_a_simulated_transient_and_back(tmp_path):
    sim, exported, back = tmp_path / "sim.zarr", tmp_path / "sim.hdf5", tmp_path / "back.zarr"
    assert invoke("simulate", "transient", "--rig", RIG, "--scene", "letters", "-o", sim).exit_code == 0
    result = invoke("export", "tal", sim, "-o", exported)
    assert result.exit_code == 0, result.output
    a = open_store(sim)
    tal = read_tal(exported)
    assert tal.grid_shape == (22, 17)    # the small rig's valid pixels: 24 x 18 less the invalid border
    volume = ",".join(str(v) for v in a.rig["volume"]["min_corner"] + a.rig["volume"]["max_corner"])
    result = invoke("import", "tal", exported, "-o", back, f"--volume={volume}", "--voxel-size", "0.1")
    assert result.exit_code == 0, result.output
    b = open_store(back)
    np.testing.assert_allclose(b.array("wall_points"), a.array("wall_points"), atol=1e-12)
    np.testing.assert_array_equal(b.array("pixel_index"), a.array("pixel_index") - 1)  # the border is gone
    (total_a, mean_a), (total_b, mean_b) = moments(a), moments(b)
    lit = total_a > 0
    np.testing.assert_allclose(total_b[lit], total_a[lit], rtol=1e-6)
    np.testing.assert_allclose(mean_b[lit], mean_a[lit], rtol=0, atol=1e-5)


def test_export_refuses_volume_stores(tmp_path):
    volume = tmp_path / "v.zarr"
    with create_store(volume, "volume", rig=None, settings={}) as out:
        out.put("volume", np.zeros((2, 2, 2)))
        for name in ("objective", "primal_residual", "dual_residual", "seconds"):
            out.put(name, np.zeros(1))
    result = invoke("export", "tal", volume, "-o", tmp_path / "v.hdf5")
    assert result.exit_code == 1 and "y-tal has no file format for reconstructions" in result.text
    assert not (tmp_path / "v.hdf5").exists()


def test_import_of_a_validation_file_with_truth(tmp_path):
    src = VALIDATION / "boards.hdf5"
    if not src.is_file():
        pytest.skip(f"validation files not found at {VALIDATION}")
    out, exported, back = tmp_path / "boards.zarr", tmp_path / "boards.hdf5", tmp_path / "back.zarr"
    result = invoke("import", "tal", src, "-o", out, "--volume=-1.25,-0.75,1.5,0.25,0.75,3.5", "--voxel-size",
                    "0.05", "--truth", VALIDATION / "boards.truth.npz")
    assert result.exit_code == 0, result.output
    assert "1792 wall points (56 x 32 grid)" in result.text and "volume grid 30 x 30 x 40" in result.text
    store = open_store(out, "transient", verify=True)
    assert store.settings["scene"] == "boards" and store.rig["camera"]["vignetting"] is False
    depth = store.array("truth/depth_m")
    assert depth.shape == (30, 30)
    np.testing.assert_allclose(np.unique(np.round(depth[np.isfinite(depth)], 3)), [1.628, 2.208, 2.868])
    np.testing.assert_allclose(np.unique(store.array("truth/albedo")), [0.0, 0.3, 0.6, 1.0])
    coverage = store.array("truth/coverage")
    assert np.all(coverage[np.isfinite(depth)] > 0) and coverage.max() == 1.0
    # evaluate reads the stored maps on the grid reconstruct builds from the store's rig
    from nlospipe.reconstruction.problem import rig_of
    from nlospipe.scenes.stored_truth import truth_for

    stored = truth_for(store, volume_grid(rig_of(store)))
    np.testing.assert_array_equal(stored["depth_m"], depth)
    from nlospipe.forward.wall_patches import auto_bin

    assert auto_bin(rig_of(store), 0.05) == 2    # 2 x 2 points of 2.5 cm per 5 cm patch, as before import existed
    assert invoke("export", "tal", out, "-o", exported).exit_code == 0
    assert invoke("import", "tal", exported, "-o", back, "--volume=-1.25,-0.75,1.5,0.25,0.75,3.5",
                  "--voxel-size", "0.05").exit_code == 0
    a, b = open_store(out), open_store(back)
    np.testing.assert_array_equal(b.array("wall_points"), a.array("wall_points"))
    (total_a, mean_a), (total_b, mean_b) = moments(a), moments(b)
    np.testing.assert_allclose(total_b, total_a, rtol=1e-6)
    np.testing.assert_allclose(mean_b, mean_a, rtol=0, atol=1e-5)


def _truth_file(path):
    """A 1 cm truth map over the synthetic capture's volume box: one board at 1.4 m."""
    x_m = np.arange(-0.595, 0.2, 0.01)
    y_m = np.arange(-0.295, 0.3, 0.01)
    depth = np.full((len(y_m), len(x_m)), np.nan)
    depth[10:40, 20:50] = 1.4
    np.savez(path, x_m=x_m, y_m=y_m, depth_m=depth, albedo=np.where(np.isfinite(depth), 1.0, 0.0))
    return path


def test_evaluate_at_another_voxel_size_reads_the_imported_truth_file(tmp_path):
    """A volume on other columns than the import's is scored against the truth file the import read
    (before: against a catalogue scene of the same name, silently); without that file, a clear
    error."""
    from nlospipe.grid import VoxelGrid
    from nlospipe.scenes.truth_file import truth_on_grid
    from nlospipe.stages.evaluate import evaluate

    src, out, truth = tal_file(tmp_path / "a.hdf5"), tmp_path / "t.zarr", _truth_file(tmp_path / "truth.npz")
    assert import_tal(src, out, "--truth", truth).exit_code == 0
    volume = tmp_path / "v.zarr"
    result = invoke("reconstruct", out, "-o", volume, "--voxel-size", "0.2", "--max-iter", "3")
    assert result.exit_code == 0, result.output  # the automatic bin (4 at 0.2 m) is capped at 3 on 6 x 4 points
    assert open_store(volume).metadata["model"]["pixel_bin"] == 3
    metrics = evaluate(volume, out)
    grid = VoxelGrid.from_dict(open_store(volume).metadata["grid"])
    with np.load(truth) as data:
        want = truth_on_grid(data["x_m"], data["y_m"], data["depth_m"], data["albedo"], grid)
    assert metrics["occupied_columns"] == int(np.isfinite(want["depth_m"]).sum()) > 0
    with np.load(truth) as data:  # the file edited since the import read it: mirrored, say
        mirrored = {key: data[key] for key in data.files} | {"depth_m": data["depth_m"][:, ::-1]}
    original = truth.read_bytes()
    np.savez(truth, **mirrored)
    result = invoke("evaluate", volume, "--truth", out)
    assert result.exit_code == 1 and "has changed since" in result.text, result.output
    truth.write_bytes(original)
    assert invoke("evaluate", volume, "--truth", out).exit_code == 0
    truth.rename(tmp_path / "moved.npz")
    result = invoke("evaluate", volume, "--truth", out)
    assert result.exit_code == 1 and "is not there to re-derive it" in result.text, result.output


def test_bad_truth_files_are_named(tmp_path):
    src = tal_file(tmp_path / "a.hdf5")
    text = tmp_path / "notes.txt"
    text.write_text("not numbers")
    partial = tmp_path / "partial.npz"
    np.savez(partial, x_m=np.zeros(3), y_m=np.zeros(3), depth_m=np.zeros((3, 3)))
    with np.load(_truth_file(tmp_path / "m.npz")) as data:  # the good file in centimetres
        np.savez(tmp_path / "cm.npz", **{k: data[k] * (100.0 if k != "albedo" else 1.0) for k in data.files})
    for path, message in ((text, "is not a readable .npz archive"), (partial, "lacks the array(s) albedo"),
                          (tmp_path / "cm.npz", "puts no surface inside the volume box: its depths span 140-140")):
        result = import_tal(src, tmp_path / "t.zarr", "--truth", path)
        assert result.exit_code == 1 and message in result.text, result.output
        assert "allow_pickle" not in result.text and not (tmp_path / "t.zarr").exists()


def test_a_box_without_signal_and_an_l1_out_of_range_are_named(tmp_path):
    """A box whose paths land in the window but where the data hold no light warns that the volume
    will be empty (it wrote an empty volume without a word); a box no path from which lands in
    the window at all is refused, naming both time ranges; an --l1 above NNLS's range under
    --solver auto says where it applies (it was dropped without a word)."""
    light = np.zeros((BINS, SX * SY), np.float32)
    light[:3] = 1.0  # light in the first bins only, before any path from the box arrives
    src, out = tal_file(tmp_path / "a.hdf5", H=light), tmp_path / "late.zarr"
    assert invoke("import", "tal", src, "-o", out, "--volume=-0.6,-0.3,1.4,0.2,0.3,1.8", "--voxel-size",
                  "0.1").exit_code == 0
    result = invoke("reconstruct", out, "-o", tmp_path / "v.zarr", "--max-iter", "2", "--data-support", "on",
                    "--l1", "2")
    assert result.exit_code == 0, result.output
    assert "no voxel of the volume box has signal" in result.text
    assert "above NNLS's range [0, 1]" in result.text
    assert "the volume explains only 0.0 % of the data's energy" in result.text
    near = tmp_path / "near.zarr"  # VOLUME's paths (23.6-28.5 ns) run past both ends of the window
    assert import_tal(src, near).exit_code == 0
    result = invoke("reconstruct", near, "-o", tmp_path / "n.zarr", "--max-iter", "2")
    assert result.exit_code == 0 and "warning: the data's time window ends at 26.5 ns, before the last arrival" \
        in result.text and "starts at 24.1 ns, after the first arrival" in result.text, result.output
    far = tmp_path / "far.zarr"
    assert invoke("import", "tal", src, "-o", far, "--volume=-0.6,-0.3,6.0,0.2,0.3,6.8", "--voxel-size",
                  "0.1").exit_code == 0
    result = invoke("reconstruct", far, "-o", tmp_path / "w.zarr", "--max-iter", "2")
    assert result.exit_code == 1 and "no path through the hidden-volume box lands in the data's time window" in \
        result.text and "the data cover 24.1-26.5 ns" in result.text, result.output


def test_info_of_an_import_does_not_claim_electrons(tmp_path):
    src, out = tal_file(tmp_path / "a.hdf5"), tmp_path / "t.zarr"
    assert import_tal(src, out).exit_code == 0
    result = invoke("info", out)
    assert result.exit_code == 0 and "the input's arbitrary units" in result.text, result.output
    from nlospipe.cli.info import shown_units

    assert shown_units("electrons/frame per bin", True) == "electrons/frame per bin"
    assert shown_units("m", False) == "m"


def test_a_voxel_size_that_does_not_divide_the_box_is_noted(tmp_path):
    src = tal_file(tmp_path / "a.hdf5")
    result = invoke("import", "tal", src, "-o", tmp_path / "t.zarr", f"--volume={VOLUME}", "--voxel-size", "0.07")
    assert result.exit_code == 0, result.output
    assert "does not divide the box; the grid covers 0.77 x 0.56 x 0.77 m of the box's 0.8 x 0.6 x 0.8 m" in result.text
    assert "does not divide" not in import_tal(src, tmp_path / "u.zarr").text
    fine = invoke("import", "tal", src, "-o", tmp_path / "f.zarr", f"--volume={VOLUME}", "--voxel-size", "0.002")
    assert fine.exit_code == 0 and "a coarser --voxel-size is likely needed" in fine.text, fine.output


def test_negative_samples_of_an_import_are_warned_about(tmp_path):
    h = np.random.default_rng(1).random((BINS, SX * SY)).astype(np.float32)
    h[::7] *= -1.0  # every seventh bin negative
    src, out = tal_file(tmp_path / "a.hdf5", H=h), tmp_path / "t.zarr"
    assert import_tal(src, out).exit_code == 0
    result = invoke("reconstruct", out, "-o", tmp_path / "v.zarr", "--max-iter", "2")
    assert result.exit_code == 0 and "of the samples" in result.text and "are negative" in result.text, result.output
    clean = tal_file(tmp_path / "b.hdf5")
    assert import_tal(clean, tmp_path / "u.zarr").exit_code == 0
    assert "are negative" not in invoke("reconstruct", tmp_path / "u.zarr", "-o", tmp_path / "w.zarr",
                                        "--max-iter", "2").text
    flipped = tal_file(tmp_path / "c.hdf5", H=-np.abs(h))  # every sample negative: the sign is flipped
    assert import_tal(flipped, tmp_path / "f.zarr").exit_code == 0
    result = invoke("reconstruct", tmp_path / "f.zarr", "-o", tmp_path / "x.zarr", "--max-iter", "2")
    assert result.exit_code == 1 and "has no positive sample" in result.text and "sign looks flipped" in result.text


def test_help_states_the_units():
    text = " ".join(runner.invoke(app, ["import", "tal", "--help"]).output.split())
    for phrase in ("MINX,MINY,MINZ,MAXX,MAXY,MAXZ in metres", "voxel edge of the volume grid, metres",
                   "bin width of the store's time axis in ns", "indexed (y, x)"):
        assert phrase in text, phrase
    text = " ".join(runner.invoke(app, ["export", "tal", "--help"]).output.split())
    assert "metres of optical path" in text


def test_export_overwrite_replaces_only_its_own_files(tmp_path):
    """--overwrite replaces a file that export wrote, never the render the store was imported
    from (a rebinned copy would take its place) nor any other file; both stay byte for byte."""
    src, store = tal_file(tmp_path / "render.hdf5"), tmp_path / "t.zarr"
    assert import_tal(src, store).exit_code == 0
    original = src.read_bytes()
    notes = tmp_path / "notes.txt"
    notes.write_text("precious")
    other = tal_file(tmp_path / "other.hdf5", seed=5)  # a tal file that nlospipe did not export
    for target, message in ((src, "is the file"), (notes, "is not a file that nlospipe export wrote"),
                            (other, "is not a file that nlospipe export wrote")):
        before = target.read_bytes()
        result = invoke("export", "tal", store, "-o", target, "--overwrite")
        assert result.exit_code == 1 and message in result.text, result.output
        assert target.read_bytes() == before
    assert src.read_bytes() == original
    mine = tmp_path / "mine.hdf5"
    assert invoke("export", "tal", store, "-o", mine).exit_code == 0
    assert invoke("export", "tal", store, "-o", mine, "--overwrite").exit_code == 0


def test_coarse_to_fine_on_an_import_seeds_relative_to_its_coarse_volume(tmp_path):
    """An import's units are arbitrary (values near 1e-6 on the renders): the coarse solve's seed
    columns are chosen relative to its own volume, as detection is, where the absolute 0.1 seeded
    none and left only the coarse volume."""
    src, out = tal_file(tmp_path / "a.hdf5"), tmp_path / "t.zarr"
    assert import_tal(src, out).exit_code == 0
    result = invoke("reconstruct", out, "-o", tmp_path / "v.zarr", "--coarse-to-fine", "2", "--depth-substeps", "1",
                    "--max-iter", "5", "--irl1-rounds", "1")
    assert result.exit_code == 0, result.output
    seeds = open_store(tmp_path / "v.zarr").metadata["coarse_to_fine"]
    assert seeds["seed_columns"] > 0 and seeds["active_voxels"] > 0 and seeds["seed_threshold"] < 0.1
    assert "found no surface" not in result.text


def test_admm_only_settings_under_nnls_are_named_as_ignored(tmp_path):
    """--tv, --signed, --precondition ... under NNLS (the solver for time-resolved data) changed
    nothing and said nothing; now a note names them, and a plain run has no such note."""
    src, out = tal_file(tmp_path / "a.hdf5"), tmp_path / "t.zarr"
    assert import_tal(src, out).exit_code == 0
    result = invoke("reconstruct", out, "-o", tmp_path / "v.zarr", "--max-iter", "2", "--tv", "0.5", "--signed",
                    "--precondition")
    assert result.exit_code == 0, result.output
    assert "note: NNLS, which --solver auto chose here, has no --tv, --signed, --precondition" in result.text
    plain = invoke("reconstruct", out, "-o", tmp_path / "w.zarr", "--max-iter", "2")
    assert plain.exit_code == 0 and "NNLS, which --solver" not in plain.text


def test_bins_too_wide_to_tell_depths_apart_are_warned_about(tmp_path):
    """A transient whose bins are wider than half the spread of the box's arrivals holds no depth:
    a warning says so (one 7 m bin scored recall 0 with 320 columns 'detected' without a word)."""
    wide = np.random.default_rng(1).random((3, SX * SY)).astype(np.float32)
    src, out = tal_file(tmp_path / "a.hdf5", H=wide, delta_t_m=3.0, t_start_m=0.0), tmp_path / "t.zarr"
    assert import_tal(src, out).exit_code == 0
    result = invoke("reconstruct", out, "-o", tmp_path / "v.zarr", "--max-iter", "2")
    assert result.exit_code == 0 and "cannot tell its depths apart" in result.text, result.output
    fine = tal_file(tmp_path / "b.hdf5")
    assert import_tal(fine, tmp_path / "u.zarr").exit_code == 0
    assert "cannot tell its depths apart" not in invoke("reconstruct", tmp_path / "u.zarr", "-o", tmp_path / "w.zarr",
                                                         "--max-iter", "2").text
