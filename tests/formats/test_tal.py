"""y-tal's capture format: round trips, the time conversion to total path time, refusals, a real file."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from nlospipe.errors import NlosError
from nlospipe.formats.tal import TalCapture, read_tal, scene_name, write_tal
from nlospipe.grid import C_LIGHT_M_PER_NS, VoxelGrid
from nlospipe.scenes.truth_file import truth_on_grid
from nlospipe.stages.interchange import fit_plane, rebin, to_common_axis, to_tal_axis

VALIDATION = Path(__file__).resolve().parents[2].parent / "shared" / "validation"

SX, SY, BINS, DT, T_START = 4, 3, 50, 0.01, 2.5
SENSOR, LASER, SPOT = np.array([1.0, 0.0, 2.0]), np.array([1.1, 0.0, 2.0]), np.array([-0.3, 0.0, 0.0])


def grid_points(sx=SX, sy=SY, spacing=0.05):
    """(sx, sy, 3) points on the wall z = 0: x grows with the first index, y with the second."""
    ix, iy = np.meshgrid(np.arange(sx), np.arange(sy), indexing="ij")
    return np.stack([-0.2 + spacing * ix, -0.05 + spacing * iy, np.zeros(ix.shape)], axis=-1)


def write_raw(path: Path, drop=(), **override):
    """A tal file written with h5py directly (not write_tal), H[t, ix, iy] = 1000 t + 10 ix + iy."""
    t, ix, iy = np.meshgrid(np.arange(BINS), np.arange(SX), np.arange(SY), indexing="ij")
    grid = grid_points()
    data = {
        "H": (1000.0 * t + 10 * ix + iy).astype(np.float32), "H_format": np.array([1], np.int32),
        "sensor_grid_xyz": grid.astype(np.float32), "sensor_grid_normals": np.broadcast_to([0, 0, 1.0], grid.shape),
        "sensor_grid_format": np.array([2], np.int32), "sensor_xyz": SENSOR, "laser_grid_xyz": SPOT.reshape(1, 1, 3),
        "laser_grid_normals": np.array([0, 0, 1.0]).reshape(1, 1, 3), "laser_grid_format": np.array([2], np.int32),
        "laser_xyz": LASER, "t_start": np.float64(T_START), "delta_t": np.float64(DT),
        "t_accounts_first_and_last_bounces": np.bool_(False), "scene_info": "renderer: test\nscene: cubes\n",
    } | override
    with h5py.File(path, "w") as f:
        for key, value in data.items():
            if key not in drop:
                f[key] = value
    return path


def capture(H=None, grid_shape=(SX, SY), flag=False, points=None, t_start=T_START, dt=DT):
    points = grid_points().reshape(-1, 3) if points is None else points
    H = np.zeros((BINS, len(points)), np.float32) if H is None else H
    return TalCapture(H=H, grid_shape=grid_shape, sensor_points=points,
                      sensor_normals=np.broadcast_to([0, 0, 1.0], points.shape).copy(), sensor_origin=SENSOR,
                      laser_origin=LASER, laser_spot=SPOT, laser_normal=np.array([0, 0, 1.0]), t_start_m=t_start,
                      delta_t_m=dt, accounts_first_last=flag, scene_info="scene: cubes\n")


def test_read_flattens_the_grid_x_major(tmp_path):
    cap = read_tal(write_raw(tmp_path / "a.hdf5"))
    assert cap.grid_shape == (SX, SY) and cap.H.shape == (BINS, SX * SY)
    ix, iy = 2, 1
    np.testing.assert_array_equal(cap.H[:, ix * SY + iy], 1000.0 * np.arange(BINS) + 10 * ix + iy)
    np.testing.assert_allclose(cap.sensor_points[ix * SY + iy], grid_points()[ix, iy], atol=1e-7)
    assert (cap.t_start_m, cap.delta_t_m, cap.accounts_first_last) == (T_START, DT, False)
    assert scene_name(cap.scene_info) == "cubes"
    np.testing.assert_array_equal(cap.laser_spot, SPOT)


@pytest.mark.parametrize("grid_shape", [(SX, SY), None])
@pytest.mark.parametrize("flag", [False, True])
def test_write_then_read_round_trip(tmp_path, grid_shape, flag):
    rng = np.random.default_rng(0)
    original = capture(rng.random((BINS, SX * SY)).astype(np.float32), grid_shape, flag)
    path = write_tal(tmp_path / "b.hdf5", original)
    again = read_tal(path)
    np.testing.assert_array_equal(again.H, original.H)
    assert again.grid_shape == grid_shape and again.accounts_first_last is flag
    for name in ("sensor_points", "sensor_normals", "sensor_origin", "laser_origin", "laser_spot", "laser_normal"):
        np.testing.assert_array_equal(getattr(again, name), getattr(original, name))
    assert (again.t_start_m, again.delta_t_m, again.scene_info) == (T_START, DT, "scene: cubes\n")
    with h5py.File(path, "r") as f:    # y-tal's enum types, as tal.io writes them
        assert h5py.check_enum_dtype(f["H_format"].dtype)["T_Sx_Sy" if grid_shape else "T_Si"] == f["H_format"][0]
        assert f["H"].shape == ((BINS, SX, SY) if grid_shape else (BINS, SX * SY))
        assert f["laser_grid_xyz"].shape == ((1, 1, 3) if grid_shape else (1, 3))
    assert not list(tmp_path.glob("*.tmp-*"))


def test_write_refuses_an_existing_file_without_overwrite(tmp_path):
    path = write_tal(tmp_path / "c.hdf5", capture())
    with pytest.raises(NlosError, match="already exists; pass --overwrite"):
        write_tal(path, capture())
    write_tal(path, capture(flag=True), overwrite=True)
    assert read_tal(path).accounts_first_last is True


@pytest.mark.parametrize("change, message", [
    (dict(laser_grid_xyz=np.array([[-0.3, 0, 0], [-0.2, 0, 0]]), laser_grid_normals=np.array([[0, 0, 1.0]] * 2)),
     "has 2 laser points; nlospipe models one laser spot"),
    (dict(laser_grid_xyz=grid_points(), laser_grid_normals=np.broadcast_to([0, 0, 1.0], (SX, SY, 3))),
     "is a confocal capture"),
    (dict(H_format=np.array([2], np.int32)), r"H_format 2 \(T_Lx_Ly_Sx_Sy\) has a laser index"),
    (dict(H_format=np.array([4], np.int32)), r"H_format 4 \(T_Li_Si\) has a laser index"),
    (dict(H_format=np.array([7], np.int32)), "unknown or unsupported H_format 7"),
    (dict(H=np.full((BINS, SX, SY), np.nan, np.float32)), f"dataset 'H' holds {BINS * SX * SY} non-finite"),
    (dict(sensor_grid_xyz=grid_points(SX + 1)), r"sensor_grid_xyz has shape \(5, 3, 3\)"),
    (dict(delta_t=np.float64(0.0)), "delta_t must be > 0"),
])
def test_refusals_name_the_problem(tmp_path, change, message):
    with pytest.raises(NlosError, match=message):
        read_tal(write_raw(tmp_path / "bad.hdf5", **change))


def test_refuses_missing_datasets_and_other_files(tmp_path):
    with pytest.raises(NlosError, match="not a y-tal capture: dataset\\(s\\) delta_t, t_accounts_first_and_last"):
        read_tal(write_raw(tmp_path / "m.hdf5", drop=("delta_t", "t_accounts_first_and_last_bounces")))
    text = tmp_path / "notes.hdf5"
    text.write_text("not hdf5")
    with pytest.raises(NlosError, match="is not an HDF5 file"):
        read_tal(text)
    with pytest.raises(NlosError, match="does not exist"):
        read_tal(tmp_path / "missing.hdf5")


def test_enum_names_in_the_file_take_precedence(tmp_path):
    """A file whose own enum type names its value is read by that name (not by our table)."""
    path = write_raw(tmp_path / "e.hdf5", drop=("H_format",))
    with h5py.File(path, "a") as f:
        dtype = h5py.enum_dtype({"UNKNOWN": 0, "T_Sx_Sy": 5}, basetype="i")
        f.create_dataset("H_format", data=np.array([5], np.int32), dtype=dtype)
    assert read_tal(path).grid_shape == (SX, SY)


def test_scene_info_as_a_group_or_empty(tmp_path):
    path = write_raw(tmp_path / "g.hdf5", drop=("scene_info",))
    with h5py.File(path, "a") as f:
        group = f.create_group("scene_info")
        group["scene"] = "cubes"
        group["spp"] = 100
    cap = read_tal(path)
    assert cap.scene_info == "scene: cubes\nspp: 100\n" and scene_name(cap.scene_info) == "cubes"
    path = write_raw(tmp_path / "e.hdf5", scene_info=h5py.Empty("f"))
    assert read_tal(path).scene_info is None
    assert read_tal(write_raw(tmp_path / "n.hdf5", drop=("scene_info",))).scene_info is None


# ----------------------------------------------------------------------- time conversion

def delta_capture(flag, path_m, point, mass=3.0):
    """One arrival of ``mass`` at total path ``path_m`` (m) in wall point ``point``; zeros elsewhere."""
    cap = capture(flag=flag)
    shift = cap.fixed_legs_m()[point]
    k = int(np.floor((path_m - T_START - shift) / DT))
    H = np.zeros((BINS, SX * SY), np.float32)
    H[k, point] = mass
    return capture(H, flag=flag), k, shift


def test_fixed_legs_are_the_first_and_last_bounce():
    cap = capture()
    w = cap.sensor_points[5]
    assert cap.fixed_legs_m()[5] == pytest.approx(np.linalg.norm(SPOT - LASER) + np.linalg.norm(w - SENSOR), abs=1e-12)
    np.testing.assert_array_equal(capture(flag=True).fixed_legs_m(), 0.0)


def test_delta_arrival_lands_in_its_total_path_bin_flag_false():
    """The point nearest the sensor has the smallest shift, so its bins align with the common axis:
    its arrival lands whole in one bin, whose centre is the box centre in total path time."""
    cap = capture()
    near = int(np.argmin(cap.fixed_legs_m()))
    total_path = T_START + cap.fixed_legs_m()[near] + 17.3 * DT
    delta, k, shift = delta_capture(False, total_path, near)
    transient, start, step = to_common_axis(delta)
    assert step == DT and start == pytest.approx(T_START + shift, abs=1e-12)
    assert k == 17
    hit = np.flatnonzero(transient[near])
    assert hit.tolist() == [k] and transient[near, k] == pytest.approx(3.0, rel=1e-12)
    centre = start + (hit[0] + 0.5) * step
    assert start + hit[0] * step <= total_path < start + (hit[0] + 1) * step
    assert centre / C_LIGHT_M_PER_NS == pytest.approx((T_START + shift + (k + 0.5) * DT) / C_LIGHT_M_PER_NS)
    # every other point is zero; the common axis spans every point's shifted bins
    assert np.count_nonzero(transient) == 1
    assert start + transient.shape[1] * step >= T_START + cap.fixed_legs_m().max() + BINS * DT - 1e-12


def test_delta_arrival_of_an_unaligned_point_keeps_its_mass_and_centroid():
    cap = capture()
    far = int(np.argmax(cap.fixed_legs_m()))
    total_path = T_START + cap.fixed_legs_m()[far] + 20.6 * DT
    delta, k, shift = delta_capture(False, total_path, far)
    transient, start, step = to_common_axis(delta)
    row = transient[far]
    hit = np.flatnonzero(row)
    assert len(hit) <= 2 and row.sum() == pytest.approx(3.0, rel=1e-12)
    centres = start + (np.arange(len(row)) + 0.5) * step
    # a box spread over two bins of its own width keeps its centre exactly
    assert (row @ centres) / row.sum() == pytest.approx(T_START + shift + (k + 0.5) * DT, abs=1e-9)
    assert any(start + j * step <= total_path < start + (j + 1) * step for j in hit)


def test_bins_that_already_hold_total_path_are_not_shifted():
    delta, k, shift = delta_capture(True, T_START + 31.5 * DT, 7)
    assert shift == 0.0
    transient, start, step = to_common_axis(delta)
    assert start == T_START and transient.shape[1] == BINS
    np.testing.assert_array_equal(transient, delta.H.T)    # an aligned axis of the same step copies exactly
    assert np.flatnonzero(transient[7]).tolist() == [31]


def test_coarser_step_conserves_mass():
    rng = np.random.default_rng(1)
    cap = capture(rng.random((BINS, SX * SY)).astype(np.float32))
    transient, start, step = to_common_axis(cap, 3 * DT)
    assert step == 3 * DT
    np.testing.assert_allclose(transient.sum(axis=1), cap.H.sum(axis=0, dtype=np.float64), rtol=1e-12)
    assert start + transient.shape[1] * step >= T_START + cap.fixed_legs_m().max() + BINS * DT - 1e-12


def test_to_tal_axis_inverts_the_shift_in_mass_and_centroid():
    """Rebinning at one step keeps each row's total and first moment exactly, so there and back again does."""
    rng = np.random.default_rng(2)
    cap = capture(rng.random((BINS, SX * SY)).astype(np.float32))
    transient, start, step = to_common_axis(cap)
    H, t_start = to_tal_axis(transient, start, step, cap.fixed_legs_m())
    assert t_start <= T_START + 1e-12
    np.testing.assert_allclose(H.sum(axis=0), cap.H.sum(axis=0, dtype=np.float64), rtol=1e-12)
    before = (np.arange(BINS) + 0.5) @ cap.H.astype(np.float64) * DT + T_START * cap.H.sum(axis=0, dtype=np.float64)
    after = (np.arange(H.shape[0]) + 0.5) @ H * DT + t_start * H.sum(axis=0)
    np.testing.assert_allclose(after, before, rtol=1e-10)


def test_rebin_matches_a_brute_force_overlap():
    """Output bin j gets each input bin's content times the fraction of it that overlaps bin j."""
    rng = np.random.default_rng(3)
    values = rng.random((3, 7))
    start, step, out_start, out_step, out_bins = np.array([0.13, -0.4, 0.0]), 0.1, -0.2, 0.25, 5
    expected = np.zeros((3, out_bins))
    for n in range(3):
        for k in range(7):
            a = start[n] + k * step
            for j in range(out_bins):
                lo, hi = out_start + j * out_step, out_start + (j + 1) * out_step
                expected[n, j] += values[n, k] * max(0.0, min(hi, a + step) - max(lo, a)) / step
    np.testing.assert_allclose(rebin(values, start, step, out_start, out_step, out_bins), expected, atol=1e-12)


def test_plane_fit_and_truth_maps():
    points = grid_points().reshape(-1, 3)
    centroid, normal, residual = fit_plane(points)
    assert residual < 1e-12 and abs(abs(normal[2]) - 1) < 1e-12
    # truth: a 1 cm sample grid over two 5 cm columns; the left column half covered at 2.0 m
    grid = VoxelGrid((0.025, 0.025, 1.975), (0.05, 0.05, 0.05), (3, 1, 2))
    x_m = 0.005 + 0.01 * np.arange(10)
    y_m = 0.005 + 0.01 * np.arange(5)
    depth = np.full((5, 10), np.nan)
    depth[:, :2] = 2.01   # in voxel 1 (2.0 to 2.05 m)
    depth[:, 2] = 2.06    # in voxel 2; the sample nearest the left column's centre (x = 0.025)
    albedo = np.where(np.isfinite(depth), 0.5, 0.0)
    maps = truth_on_grid(x_m, y_m, depth, albedo, grid)
    np.testing.assert_allclose(maps["depth_m"], [[2.06, np.nan]])
    np.testing.assert_allclose(maps["albedo"], [[0.5, 0.0]])
    np.testing.assert_allclose(maps["coverage"], [[0.6, 0.0]])
    np.testing.assert_allclose(maps["occupancy"][:, 0, 0], [0.0, 0.4, 0.2])


# ----------------------------------------------------------------------- a real file

@pytest.fixture(scope="module")
def boards():
    path = VALIDATION / "boards.hdf5"
    if not path.is_file():
        pytest.skip(f"validation files not found at {VALIDATION}")
    return read_tal(path)


def test_real_file_reads_as_the_readme_says(boards):
    assert boards.H.shape == (700, 56 * 32) and boards.grid_shape == (56, 32)
    assert (boards.t_start_m, boards.delta_t_m, boards.accounts_first_last) == (2.5, 0.01, False)
    np.testing.assert_allclose(boards.sensor_points[0], [-0.7875, -0.3875, 0.0], atol=1e-6)
    np.testing.assert_allclose(boards.sensor_points[1], [-0.7875, -0.3625, 0.0], atol=1e-6)  # iy grows first
    np.testing.assert_allclose(boards.laser_spot, [-0.7, 0, 0], atol=1e-6)
    assert scene_name(boards.scene_info) == "boards"


TRUTH_SLACK_BINS = 0.5
"""The truth samples lie 1 cm apart: where a board's edge falls between two samples, the real shortest
path is up to about half a sample (0.5 cm = half a 1 cm bin) shorter than the samples' shortest."""


def test_real_file_first_arrivals_match_the_truth_surface(boards):
    """For each wall point w, the shortest path p = |l0 - l| + |l - x| + |x - w| + |w - c| over the truth's
    surface samples x lies in the first non-zero bin, natively (t_start + k dt + |l - l0| + |w - c| up to
    dt more) and after import: there the native box holding p spreads over its bin and the next, so the
    first non-zero bin's centre lies from 1.5 bins before p to 0.5 after (plus the truth's sampling slack)."""
    truth = np.load(VALIDATION / "boards.truth.npz")
    x, y = np.meshgrid(truth["x_m"], truth["y_m"])
    surface = np.isfinite(truth["depth_m"])
    samples = np.stack([x[surface], y[surface], truth["depth_m"][surface]], axis=1)
    w = boards.sensor_points
    shortest = (np.linalg.norm(boards.laser_spot - boards.laser_origin)
                + np.linalg.norm(w - boards.sensor_origin, axis=1)
                + (np.linalg.norm(samples - boards.laser_spot, axis=1)[None, :]
                   + np.linalg.norm(samples[None, :, :] - w[:, None, :], axis=2)).min(axis=1))
    native_first = np.argmax(boards.H > 0, axis=0)
    into_bin = ((shortest - (boards.t_start_m + native_first * boards.delta_t_m + boards.fixed_legs_m()))
                / boards.delta_t_m)
    assert into_bin.min() >= -1e-6 and into_bin.max() < 1 + TRUTH_SLACK_BINS, np.percentile(into_bin, [0, 50, 100])
    transient, start, step = to_common_axis(boards)
    first = np.argmax(transient > 0, axis=1)
    offset = (start + (first + 0.5) * step - shortest) / step      # bins
    assert offset.min() >= -1.5 - TRUTH_SLACK_BINS and offset.max() <= 0.5, np.percentile(offset, [0, 50, 100])
    assert abs(np.median(offset)) <= 1.0
    np.testing.assert_allclose(transient.sum(axis=1), boards.H.sum(axis=0, dtype=np.float64), rtol=1e-6)
