"""Geometry calibration on synthetic target images with a known true camera.

What these tests cover: dot detection and ordering, the least-squares fit of intrinsics and
pose, the per-pixel wall map and the laser-spot locator, on images rendered with the *same*
pinhole model the fit uses (no lens distortion, blur, vignetting of the image or lighting
changes). They check that the pipeline recovers a camera that differs from the rig file's
nominal one; they do not show robustness to real optics.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nlospipe.errors import NlosError, SettingsError
from nlospipe.rig.camera_calibration import calibrate_camera, locate_spot
from nlospipe.rig.camera_model import PinholeCamera, plane_wall_map
from nlospipe.rig.geometry import wall_map
from nlospipe.rig.geometry_calibration import calibrate_geometry, load_geometry
from nlospipe.rig.targets import DotGrid, Placement, apply_homography, detect_dots, homography
from nlospipe.simulator.targets import render_dot_grid, render_spot, view_placements
from nlospipe.stages.target_images import TargetImageSettings, write_target_images

WALL = ([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])


def perturbed(nominal: PinholeCamera) -> PinholeCamera:
    rotation = Rotation.from_rotvec(np.radians([0.4, -0.3, 0.2])).as_matrix() @ nominal.rotation
    return PinholeCamera(nominal.focal_px * 1.03, (nominal.principal_px[0] + 0.8, nominal.principal_px[1] - 0.6),
                         rotation, nominal.centre + np.array([0.02, -0.01, 0.015]), nominal.width_px, nominal.height_px)


def paper_target():
    grid = DotGrid(5, 7, 0.08, 0.02)
    placement = Placement.make([-0.24, 0.16, 0.0], [1, 0, 0], [0, -1, 0])
    return grid, placement


def test_rig_camera_reproduces_the_rig_wall_map(paper_rig):
    points, normals = plane_wall_map(PinholeCamera.from_rig(paper_rig), *WALL)
    np.testing.assert_allclose(points, wall_map(paper_rig).points, atol=1e-12)
    np.testing.assert_allclose(normals[..., 2], 1.0)


def test_homography_maps_its_points():
    src = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.2]], float)
    h_true = np.array([[2.0, 0.1, 3.0], [0.2, 1.5, -1.0], [0.01, 0.02, 1.0]])
    dst = apply_homography(h_true, src)
    np.testing.assert_allclose(apply_homography(homography(src, dst), src), dst, atol=1e-9)


def test_dots_are_detected_in_grid_order_to_a_few_hundredths_of_a_pixel(paper_rig):
    camera = perturbed(PinholeCamera.from_rig(paper_rig))
    grid, placement = paper_target()
    image = render_dot_grid(camera, grid, placement, noise=0.01)
    uv = detect_dots(image, grid)
    truth = camera.project(placement.to_world(grid.target_points()))
    assert np.abs(uv - truth).max() < 0.1


def test_calibration_recovers_the_true_camera_and_wall_points(paper_rig):
    nominal = PinholeCamera.from_rig(paper_rig)
    camera = perturbed(nominal)
    grid, placement = paper_target()
    wall_uv = detect_dots(render_dot_grid(camera, grid, placement, noise=0.01), grid)
    views = view_placements(placement, grid, camera.centre, 3, tilt_deg=20)
    views_uv = [detect_dots(render_dot_grid(camera, grid, v, noise=0.01, seed=i + 1), grid)
                for i, v in enumerate(views)]
    result = calibrate_camera(nominal, grid, placement, wall_uv, views_uv)
    assert result.estimate == "focal_principal" and result.success
    assert result.rms_all_px < 0.05
    assert abs(result.camera.focal_px / camera.focal_px - 1) < 0.01
    assert np.linalg.norm(result.camera.centre - camera.centre) < 0.01
    got, _ = plane_wall_map(result.camera, *WALL)
    true, _ = plane_wall_map(camera, *WALL)
    nominal_points, _ = plane_wall_map(nominal, *WALL)
    err = np.linalg.norm(got - true, axis=-1)
    assert np.median(err) < 5e-4 and err.max() < 1e-3                 # < 1 mm
    assert np.median(np.linalg.norm(nominal_points - true, axis=-1)) > 0.02   # the rig file was 2+ cm off


def test_laser_spot_in_view_is_located_on_the_wall(paper_rig):
    camera = perturbed(PinholeCamera.from_rig(paper_rig))
    spot = np.array([0.12, -0.05, 0.0])
    image = render_spot(camera, spot, *WALL, sigma_m=0.01, noise=0.001)
    uv, point = locate_spot(image, camera, *WALL)
    assert np.linalg.norm(point - spot) < 1e-3


def test_a_missing_dot_is_a_clear_error(paper_rig):
    camera = PinholeCamera.from_rig(paper_rig)
    grid, placement = paper_target()
    image = render_dot_grid(camera, grid, placement)
    with pytest.raises(NlosError, match="found 35 dots, expected 6 x 7 = 42"):
        detect_dots(image, DotGrid(6, 7, 0.08, 0.02))


def test_small_rig_images_through_the_geometry_file(tmp_path, small_rig):
    files = write_target_images(small_rig, tmp_path / "t", TargetImageSettings(rows=4, cols=5, fill=0.7))
    assert not files["spot_in_view"]            # the shipped rigs put the spot outside the view
    result = calibrate_geometry(small_rig, files["geometry"])
    truth = np.load(files["truth"])
    err = np.linalg.norm(result.arrays["wall_points"] - truth["points"], axis=-1)
    assert np.median(err) < 3e-3                                       # pixels are 4.4 cm wide here
    assert result.metadata["wall_shift_vs_rig_median_mm"] > 20
    assert result.metadata["reprojection_rms_all_px"] < 0.2
    np.testing.assert_allclose(result.arrays["laser_spot"], small_rig.settings.laser.spot)   # given as measured


def test_geometry_file_is_strict(tmp_path):
    path = tmp_path / "g.toml"
    path.write_text('[measured]\nlaser_spot = [0, 0, 0]\nlaser_spott = 1\n')
    with pytest.raises(SettingsError, match="unknown key 'measured.laser_spott'"):
        load_geometry(path)
    path.write_text('[target]\nrows = 3\ncols = 3\nspacing_m = 0.1\nradius_m = 0.01\norigin = [0, 0, 0]\n')
    with pytest.raises(SettingsError, match=r"\[target\] and \[images\] go together"):
        load_geometry(path)


def test_measured_wall_points_are_taken_as_given(tmp_path, small_rig):
    wall = wall_map(small_rig)
    points = wall.points + np.array([0.01, 0.0, 0.0])
    np.savez(tmp_path / "p.npz", points=points, normals=wall.normals)
    (tmp_path / "g.toml").write_text('[measured]\nwall_points = "p.npz"\n')
    result = calibrate_geometry(small_rig, tmp_path / "g.toml")
    np.testing.assert_allclose(result.arrays["wall_points"], points)
    assert result.metadata["wall_shift_vs_rig_median_mm"] == pytest.approx(10.0)
    np.savez(tmp_path / "bad.npz", points=points[:5], normals=wall.normals[:5])
    (tmp_path / "g.toml").write_text('[measured]\nwall_points = "bad.npz"\n')
    with pytest.raises(NlosError, match=r"must have shape \(18, 24, 3\)"):
        calibrate_geometry(small_rig, tmp_path / "g.toml")
