"""Rig geometry against hand-computed cases: pixel rays, wall points, masks, voxel grid, path lengths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nlospipe.errors import SettingsError
from nlospipe.rig.config import rig_from_dict
from nlospipe.rig.geometry import (
    box_arrival_range_ns,
    camera_axes,
    path_length_m,
    pixel_rays,
    time_window_note,
    valid_pixel_mask,
    volume_grid,
    wall_map,
)


def rig_with(base_rig, **sections):
    """``base_rig`` with some keys of some sections replaced, e.g. ``camera={"position": [0, 0, 2]}``."""
    plain = base_rig.to_dict()
    for section, changes in sections.items():
        plain[section].update(changes)
    return rig_from_dict(plain, base_rig.base_dir)


# Straight-on camera: at (0, 0, 2), looking at the origin of the wall z = 0, 21 x 15 px, 30 deg fov.
W, H, FOV_DEG, DIST = 21, 15, 30.0, 2.0


@pytest.fixture
def straight_rig(small_rig):
    return rig_with(small_rig, camera={"position": [0.0, 0.0, DIST], "look_at": [0.0, 0.0, 0.0],
                                       "up": [0.0, 1.0, 0.0], "width_px": W, "height_px": H,
                                       "fov_deg": FOV_DEG, "invalid_left": 0, "invalid_right": 0,
                                       "invalid_top": 0, "invalid_bottom": 0})


def test_straight_camera_axes_are_world_x_minus_y_minus_z(straight_rig):
    right, down, forward = camera_axes(straight_rig)
    np.testing.assert_allclose(forward, [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(right, [1, 0, 0], atol=1e-15)   # image x grows with world x
    np.testing.assert_allclose(down, [0, -1, 0], atol=1e-15)   # image rows grow downwards


def test_centre_pixel_ray_hits_the_wall_at_the_look_at_point(straight_rig):
    wall = wall_map(straight_rig)
    assert wall.points.shape == (H, W, 3)
    # odd sizes: pixel (7, 10) has its centre exactly on the optical axis
    np.testing.assert_allclose(pixel_rays(straight_rig)[H // 2, W // 2], [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(wall.points[H // 2, W // 2], [0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(wall.normals, np.broadcast_to([0, 0, 1], (H, W, 3)))
    assert wall.valid.all()


def test_corner_pixel_wall_points_follow_tan_half_fov(straight_rig):
    """By hand: the image half-width W/2 px spans DIST tan(fov/2) on the wall, so the centre of pixel
    (row, col) lands at x = (col + 0.5 - W/2) * s, y = -(row + 0.5 - H/2) * s with s = 2 DIST tan(fov/2) / W."""
    s = 2 * DIST * math.tan(math.radians(FOV_DEG) / 2) / W
    points = wall_map(straight_rig).points
    x_left, x_right = -(W - 1) / 2 * s, (W - 1) / 2 * s
    y_top, y_bottom = (H - 1) / 2 * s, -(H - 1) / 2 * s
    np.testing.assert_allclose(points[0, 0], [x_left, y_top, 0], atol=1e-12)
    np.testing.assert_allclose(points[0, -1], [x_right, y_top, 0], atol=1e-12)
    np.testing.assert_allclose(points[-1, 0], [x_left, y_bottom, 0], atol=1e-12)
    np.testing.assert_allclose(points[-1, -1], [x_right, y_bottom, 0], atol=1e-12)
    # square pixels: the same spacing along both image axes, everywhere
    np.testing.assert_allclose(np.diff(points[..., 0], axis=1), s, atol=1e-12)
    np.testing.assert_allclose(np.diff(points[..., 1], axis=0), -s, atol=1e-12)
    # every ray is a unit vector
    np.testing.assert_allclose(np.linalg.norm(pixel_rays(straight_rig), axis=-1), 1.0, atol=1e-15)


def test_focal_px_gives_the_same_camera_as_the_equivalent_fov(small_rig, straight_rig):
    focal = 0.5 * W / math.tan(math.radians(FOV_DEG) / 2)
    by_focal = rig_with(small_rig, camera={**straight_rig.to_dict()["camera"], "fov_deg": None, "focal_px": focal})
    np.testing.assert_allclose(wall_map(by_focal).points, wall_map(straight_rig).points, atol=1e-12)


def test_principal_point_shifts_the_optical_axis(small_rig, straight_rig):
    cam = {**straight_rig.to_dict()["camera"], "principal_px": [0.5, 0.5]}
    shifted = rig_with(small_rig, camera=cam)
    np.testing.assert_allclose(wall_map(shifted).points[0, 0], [0, 0, 0], atol=1e-15)


def test_paper_rig_sees_0653_m_of_wall_at_1_5_m(paper_rig):
    """The paper rig's fov_deg reproduces global.h: 0.653 m wide at 1.5 m."""
    cam = paper_rig.settings.camera
    assert 2 * 1.5 * math.tan(math.radians(cam.fov_deg) / 2) == pytest.approx(0.653, abs=5e-4)


def test_oblique_camera_wall_points_lie_on_the_wall_along_their_rays(small_rig):
    wall = wall_map(small_rig)
    c = np.asarray(small_rig.settings.camera.position)
    assert np.all(wall.points[..., 2] == pytest.approx(0.0, abs=1e-12))
    direction = wall.points - c
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    np.testing.assert_allclose(direction, pixel_rays(small_rig), atol=1e-12)
    # the look-at point is seen between the four centre pixels (even sizes): their mean is near it
    centre = wall.points[8:10, 11:13].reshape(-1, 3).mean(axis=0)
    assert np.linalg.norm(centre[:2]) < 0.02


def test_valid_pixel_mask_small_rig_border(small_rig):
    # small.toml: 24 x 18, invalid 1 left, 1 right, 1 top, 0 bottom
    mask = valid_pixel_mask(small_rig)
    assert mask.shape == (18, 24)
    assert mask.sum() == (24 - 1 - 1) * (18 - 1)
    assert not mask[:, 0].any() and not mask[:, -1].any() and not mask[0].any()
    assert mask[-1, 1:-1].all()                  # no invalid bottom rows
    assert mask[1:, 1:-1].all()


def test_valid_pixel_mask_asymmetric_border(small_rig):
    rig = rig_with(small_rig, camera={"invalid_left": 2, "invalid_right": 3, "invalid_top": 4, "invalid_bottom": 5})
    mask = valid_pixel_mask(rig)
    assert mask.sum() == (24 - 5) * (18 - 9)
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (4, 18 - 5 - 1, 2, 24 - 3 - 1)
    assert wall_map(rig).valid_points().shape == (mask.sum(), 3)


def test_paper_rig_has_19278_valid_pixels(paper_rig):
    # 165 x 120 with 1 column left, 2 right and 1 row top invalid: 162 x 119
    assert valid_pixel_mask(paper_rig).sum() == 19278
    assert wall_map(paper_rig).valid_points().shape == (19278, 3)


def test_paper_volume_grid(paper_rig):
    grid = volume_grid(paper_rig)
    # 1.5 x 1.5 x 2.0 m in 5 cm voxels: nz = 40, ny = 30, nx = 30; centre of voxel 0 is half a voxel in
    assert grid.shape == (40, 30, 30)
    np.testing.assert_allclose(grid.origin, (-1.225, -0.725, 1.525), atol=1e-12)
    assert grid.voxel_size == (0.05, 0.05, 0.05)
    x, y, z = grid.axes
    assert x[-1] == pytest.approx(0.225) and y[-1] == pytest.approx(0.725) and z[-1] == pytest.approx(3.475)
    centres = grid.centres()
    assert centres.shape == (40, 30, 30, 3)
    np.testing.assert_allclose(centres[3, 2, 1], (-1.225 + 0.05, -0.725 + 0.1, 1.525 + 0.15), atol=1e-12)


def test_volume_grid_shrinks_a_box_to_whole_voxels_centred(small_rig):
    # box 0.25 x 0.1 x 0.32 m with 0.1 m voxels: 2 x 1 x 3 voxels, spare 5 cm / 0 / 2 cm split evenly
    rig = rig_with(small_rig, volume={"min_corner": [0.0, 0.0, 1.0], "max_corner": [0.25, 0.1, 1.32],
                                      "voxel_size_m": 0.1})
    grid = volume_grid(rig)
    assert grid.shape == (3, 1, 2)
    np.testing.assert_allclose(grid.origin, (0.075, 0.05, 1.06), atol=1e-12)
    # a voxel size override (used by coarser reconstructions)
    assert volume_grid(rig, 0.05).shape == (6, 2, 5)


def test_path_length_hand_example():
    """Distances chosen as 3-4-5 triangles where possible; the rest are hand-computed square roots.

    l0 = (0, 3, 4), l = 0: |l0 - l| = 5.  x1 = (0, 3, 4), x2 = (4, 0, 3): |l - x| = 5, 5.
    w1 = (0, 3, 0), w2 = (4, 0, 0); c = (4, 3, 0): |w1 - c| = 4, |w2 - c| = 3.
    |x1 - w1| = 4, |x2 - w2| = 3, |x2 - w1| = |(4, -3, 3)| = sqrt(34), |x1 - w2| = |(-4, 3, 4)| = sqrt(41).
    """
    l0, spot, c = (0.0, 3.0, 4.0), (0.0, 0.0, 0.0), (4.0, 3.0, 0.0)
    x = np.array([[0.0, 3.0, 4.0], [4.0, 0.0, 3.0]])
    w = np.array([[0.0, 3.0, 0.0], [4.0, 0.0, 0.0]])
    expected = np.array([[5 + 5 + 4 + 4, 5 + 5 + math.sqrt(34) + 4],
                         [5 + 5 + math.sqrt(41) + 3, 5 + 5 + 3 + 3]])
    got = path_length_m(l0, spot, x, w, c)
    assert got.shape == (2, 2)                   # (wall points, volume points)
    np.testing.assert_allclose(got, expected, rtol=1e-15)


def test_camera_behind_the_wall_is_an_error(small_rig):
    rig = rig_with(small_rig, camera={"position": [0.0, 0.0, -2.0], "look_at": [0.0, 0.0, 0.0]})
    with pytest.raises(SettingsError, match="behind the wall"):
        wall_map(rig)


def test_camera_looking_away_from_the_wall_is_an_error(small_rig):
    rig = rig_with(small_rig, camera={"position": [0.0, 0.0, 2.0], "look_at": [0.0, 0.0, 4.0]})
    with pytest.raises(SettingsError, match="does not meet the wall"):
        wall_map(rig)


def test_field_of_view_reaching_past_the_horizon_is_an_error(small_rig):
    # camera 2 m out, looking 60 degrees off the normal with a 90 degree fov: the outer rays miss the wall
    rig = rig_with(small_rig, camera={"position": [0.0, 0.0, 2.0], "look_at": [2 * math.sqrt(3), 0.0, 0.0],
                                      "fov_deg": 90.0})
    with pytest.raises(SettingsError):
        wall_map(rig)


def test_up_parallel_to_the_view_direction_is_an_error(small_rig):
    rig = rig_with(small_rig, camera={"position": [0.0, 0.0, 2.0], "look_at": [0.0, 0.0, 0.0],
                                      "up": [0.0, 0.0, 1.0]})
    with pytest.raises(SettingsError, match="camera.up is parallel"):
        camera_axes(rig)
    with pytest.raises(SettingsError, match="camera.up is parallel"):
        wall_map(rig)


def test_vignetting_is_cos4_or_ones_when_off(straight_rig):
    from nlospipe.forward.radiometry import vignetting

    on = vignetting(straight_rig)
    assert on[H // 2, W // 2] == pytest.approx(1.0) and on[0, 0] < 0.99
    np.testing.assert_allclose(on, (pixel_rays(straight_rig) @ [0, 0, -1.0]) ** 4)
    off = rig_with(straight_rig, camera={"vignetting": False})
    assert off.settings.camera.vignetting is False and straight_rig.settings.camera.vignetting is True
    np.testing.assert_array_equal(vignetting(off), np.ones((H, W)))


def test_the_box_arrival_range_and_a_rig_in_millimetres(small_rig):
    """The coarse arrival range brackets the exact per-voxel one; camera and laser positions typed in
    millimetres put the box's light far outside C's time bins, which the note says."""
    from nlospipe.grid import C_LIGHT_M_PER_NS

    first, last = box_arrival_range_ns(small_rig)
    s = small_rig.settings
    wall = wall_map(small_rig)
    exact = path_length_m(s.laser.origin, s.laser.spot, volume_grid(small_rig).centres().reshape(-1, 3),
                          wall.valid_points(), s.camera.position) / C_LIGHT_M_PER_NS
    assert first <= exact.min() + 0.1 and exact.max() - 0.1 <= last  # within a bin of 0.33 ns
    assert last - first < 1.2 * (exact.max() - exact.min())
    assert time_window_note(small_rig) is None
    mm = rig_with(small_rig, camera={"position": [1000.0 * v for v in s.camera.position]},
                  laser={"origin": [1000.0 * v for v in s.laser.origin]})
    note = time_window_note(mm)
    assert note.startswith("warning: light from the rig's hidden-volume box arrives at 1.5") and "millimetres" in note
