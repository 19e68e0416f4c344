"""The simulated rig on the small rig: scenes, captures, frequency subsets, ground truth, calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nlospipe.forward.correlation import correlation_for_rig
from nlospipe.forward.radiometry import ambient_electrons, vignetting
from nlospipe.forward.taps import TapModel
from nlospipe.grid import C_LIGHT_M_PER_NS
from nlospipe.rig.config import rig_from_dict
from nlospipe.rig.geometry import path_length_m, valid_pixel_mask, wall_map
from nlospipe.scenes.catalog import LETTER_DEPTH_GAP_M, build_scene
from nlospipe.simulator import rig_sim


@pytest.fixture(scope="module")
def letters(small_rig):
    return rig_sim.render_scene(small_rig, "letters", seed=0)


def chi_square_band(count: int) -> float:
    """4 standard errors of the mean of ``count`` squared standard normals (mean 1, variance 2)."""
    return 4 * math.sqrt(2.0 / count)


def test_empty_scene_has_no_signal_only_ambient(small_rig):
    r = rig_sim.render_scene(small_rig, "empty")
    n_valid = int(valid_pixel_mask(small_rig).sum())
    assert r.transient.shape == (n_valid, 199) and r.difference_e.shape == (n_valid, 46)
    assert r.sample_count == 0
    assert not r.transient.any() and not r.difference_e.any() and not r.signal_e.any()
    gain = vignetting(small_rig)[valid_pixel_mask(small_rig)]
    np.testing.assert_allclose(r.ambient_e, gain * ambient_electrons(small_rig), rtol=1e-12)
    assert np.isnan(r.truth["depth_m"]).all() and not r.truth["coverage"].any()
    no_ambient = rig_sim.render_scene(small_rig, "empty", ambient=False)
    assert not no_ambient.ambient_e.any()


def test_rendered_pixels_are_the_valid_pixels_in_row_major_order(small_rig, letters):
    wall = wall_map(small_rig)
    rows, cols = np.nonzero(wall.valid)
    np.testing.assert_array_equal(letters.pixel_index, np.stack([rows, cols], axis=1))
    np.testing.assert_allclose(letters.wall_points, wall.points[rows, cols])


def near_and_far_letters(rig):
    vol = rig.settings.volume
    surfaces = build_scene("letters", vol.min_corner, vol.max_corner)
    depths = sorted({s.depth_m for s in surfaces})
    assert len(depths) == 2
    return [s for s in surfaces if s.depth_m == depths[0]], depths


def earliest_path_time_ns(rig, rectangles, wall_points, depth_shift=0.0, spacing=0.002):
    """Minimum of Eq. 9 over a dense grid (edges included) of the given rectangles, per wall point."""
    s = rig.settings
    points = []
    for r in rectangles:
        x, y = np.meshgrid(np.linspace(r.x0, r.x1, int(np.ceil((r.x1 - r.x0) / spacing)) + 1),
                           np.linspace(r.y0, r.y1, int(np.ceil((r.y1 - r.y0) / spacing)) + 1))
        points.append(np.stack([x.ravel(), y.ravel(), np.full(x.size, r.depth_m + depth_shift)], axis=1))
    length = path_length_m(s.laser.origin, s.laser.spot, np.concatenate(points), wall_points, s.camera.position)
    return length.min(axis=1) / C_LIGHT_M_PER_NS


def test_letters_earliest_arrival_matches_the_nearest_letter(small_rig, letters):
    """The first bin with signal in every pixel lies where light via the near letter (the L) arrives first.

    Bounds: the first bin's centre is at most half a bin plus one sub-bin before the earliest
    sample's time (linear splat), and at most half a bin after it; the earliest sample lies in the
    jitter cell around the true earliest point, within a cell diagonal d = sqrt(2) * 2.5 cm, and
    the path changes by at most 2 d over that distance.
    """
    near, depths = near_and_far_letters(small_rig)
    pmd = small_rig.settings.pmd
    step = pmd.time_step_ns
    fine = step / rig_sim.OVERSAMPLE
    cell = small_rig.settings.volume.voxel_size_m / 4                      # samples_per_voxel = 4
    late = 2 * math.sqrt(2) * cell / C_LIGHT_M_PER_NS
    t_near = earliest_path_time_ns(small_rig, near, letters.wall_points)
    significant = letters.transient > 1e-9 * letters.transient.max(axis=1, keepdims=True)
    assert significant.any(axis=1).all()                                    # every pixel sees the letters
    t_first = pmd.time_ns[significant.argmax(axis=1)]
    assert np.all(t_first >= t_near - 0.5 * step - fine - 1e-9)
    assert np.all(t_first <= t_near + 0.5 * step + late)
    # the bounds are tight enough to tell depth: 10 cm deeper would arrive after the upper bound
    t_deeper = earliest_path_time_ns(small_rig, near, letters.wall_points, depth_shift=0.1)
    assert np.all(t_deeper > t_near + 0.5 * step + late)
    # and the far letter (the F) arrives much later
    far = [s for s in build_scene("letters", small_rig.settings.volume.min_corner,
                                  small_rig.settings.volume.max_corner) if s.depth_m == depths[1]]
    assert np.all(earliest_path_time_ns(small_rig, far, letters.wall_points) > t_first + 3.0)


def test_letters_signal_matches_its_transient(small_rig, letters):
    assert letters.transient.min() >= 0 and letters.transient.sum() > 0
    # every signal electron arrives inside the small rig's window (22.4-88.1 ns)
    np.testing.assert_allclose(letters.transient.sum(axis=1), letters.signal_e, rtol=1e-9)
    # |D_m| <= total signal, since the correlation's magnitude is at most the demodulation contrast
    assert np.all(np.abs(letters.difference_e) <= 0.4 * letters.signal_e[:, None] * (1 + 1e-9))


def test_ground_truth_of_letters_has_two_depths_075_m_apart(small_rig, letters):
    depth = letters.truth["depth_m"]
    assert depth.shape == (8, 8) and depth.dtype == np.float32
    values = np.unique(depth[~np.isnan(depth)])
    # box z from 1.5 to 2.5 m: L at 2.0 - 0.375, F at 2.0 + 0.375
    np.testing.assert_allclose(values, [1.625, 2.375], atol=1e-6)
    assert values[1] - values[0] == pytest.approx(LETTER_DEPTH_GAP_M, abs=1e-6)
    empty = np.isnan(depth)
    assert empty.sum() > 0 and (~empty).sum() > 0
    assert np.all(letters.truth["coverage"][empty] < 0.5) and np.all(letters.truth["coverage"][~empty] >= 0.5)
    assert np.all(letters.truth["albedo"][empty] == 0)
    np.testing.assert_allclose(letters.truth["albedo"][~empty], 0.9, atol=1e-6)
    # the L (near) is on the left of the box, the F (far) on the right
    cols_near = np.nonzero(np.isclose(depth, 1.625))[1]
    cols_far = np.nonzero(np.isclose(depth, 2.375))[1]
    assert cols_near.max() < cols_far.min()
    # occupancy: the near letter's voxels are in the slice of its depth, iz = (1.625 - 1.55) / 0.1 ~ 1
    occ = letters.truth["occupancy"]
    assert occ.shape == (10, 8, 8)
    assert occ[1].sum() > 0 and occ[8].sum() > 0                            # 2.375 -> iz = 8.25 -> 8
    assert occ[[0, 2, 3, 4, 5, 6, 7, 9]].sum() == 0


def test_shallow_box_limits_the_letter_gap(small_rig):
    plain = small_rig.to_dict()
    plain["volume"]["max_corner"] = [-0.1, 0.4, 2.0]                      # box depth 0.5 m
    rig = rig_from_dict(plain, small_rig.base_dir)
    depth = rig_sim.render_scene(rig, "letters", with_measurements=False).truth["depth_m"]
    values = np.unique(depth[~np.isnan(depth)])
    gap = 0.8 * 0.5                                                        # min(0.75, 0.8 * box depth)
    np.testing.assert_allclose(values, [1.75 - gap / 2, 1.75 + gap / 2], atol=1e-6)


@pytest.mark.parametrize("frames", [2, 64])
def test_capture_measurements_are_the_mean_signal_plus_model_noise(small_rig, letters, frames):
    cap = rig_sim.add_noise(small_rig, letters, frames, seed=3)
    assert cap.measurements.shape == (18, 24, 23, 2) and cap.measurements.dtype == np.float32
    np.testing.assert_array_equal(cap.valid, valid_pixel_mask(small_rig))
    assert not cap.measurements[~cap.valid].any()
    taps = TapModel.from_sensor(small_rig.settings.sensor)
    rows, cols = letters.pixel_index.T
    got = cap.measurements[rows, cols].reshape(len(rows), -1)
    total = (letters.signal_e + letters.ambient_e)[:, None]
    z = (got - letters.difference_e / taps.gain_e_per_dn) / np.sqrt(taps.frame_variance_dn2(total) / frames)
    assert abs((z**2).mean() - 1) < chi_square_band(z.size)
    assert not cap.saturated.any()


def test_add_noise_is_reproducible_for_a_seed_and_differs_for_another(small_rig, letters):
    a = rig_sim.add_noise(small_rig, letters, 2, seed=11)
    b = rig_sim.add_noise(small_rig, letters, 2, seed=11)
    c = rig_sim.add_noise(small_rig, letters, 2, seed=12)
    for name in ("measurements", "variance", "saturated", "valid"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    # another seed: independent noise, so a - c has twice the measurement variance everywhere
    taps = TapModel.from_sensor(small_rig.settings.sensor)
    rows, cols = letters.pixel_index.T
    total = (letters.signal_e + letters.ambient_e)[:, None, None]
    z = (a.measurements - c.measurements)[rows, cols] / np.sqrt(2 * taps.frame_variance_dn2(total) / 2)
    assert abs((z**2).mean() - 1) < chi_square_band(z.size)


def test_frequency_subsets_re_simulate_identical_rows(small_rig, letters):
    full = rig_sim.add_noise(small_rig, letters, 2, seed=5)
    part = rig_sim.add_noise(small_rig, letters, 2, seed=5, frequency_indices=[17, 3])
    for f in (3, 17):
        np.testing.assert_array_equal(part.measurements[:, :, f], full.measurements[:, :, f])
        np.testing.assert_array_equal(part.variance[:, :, f], full.variance[:, :, f])
    others = [f for f in range(23) if f not in (3, 17)]
    assert not part.measurements[:, :, others].any()


def test_frames_and_samples_are_validated(small_rig, letters):
    from nlospipe.errors import SettingsError

    with pytest.raises(SettingsError, match=r"frames: 0 is out of range \(must be >= 1\)"):
        rig_sim.add_noise(small_rig, letters, 0, seed=0)
    with pytest.raises(SettingsError, match="samples_per_voxel"):
        rig_sim.render_scene(small_rig, "letters", samples_per_voxel=0)
    with pytest.raises(SettingsError, match="unknown scene 'teapot'"):
        rig_sim.render_scene(small_rig, "teapot")


# --- calibration ---------------------------------------------------------------------------------

def expected_calibration(rig, cal):
    """Per delay and measurement: patch mean of (signal electrons) c_m(t_direct,p + delay) / g (DN)."""
    s = rig.settings
    r0, r1, c0, c1 = cal.patch
    wall = wall_map(rig)
    points = wall.points[r0:r1, c0:c1][wall.valid[r0:r1, c0:c1]]
    direct = (np.linalg.norm(points - np.asarray(s.laser.origin), axis=1)
              + np.linalg.norm(points - np.asarray(s.camera.position), axis=1)) / C_LIGHT_M_PER_NS
    corr = correlation_for_rig(rig)
    c = np.stack([corr.sample(direct + d).mean(axis=1) for d in cal.delays_ns])   # (delay, M)
    return c, len(points)


def test_calibration_patch_and_delays(small_rig):
    cal = rig_sim.simulate_calibration(small_rig, frames=1, seed=0)
    assert cal.patch == (5, 13, 8, 16)                       # 8 x 8 px at the centre of 18 x 24
    wall = wall_map(small_rig)
    centre = wall.points[9, 12]
    s = small_rig.settings
    t_direct = (np.linalg.norm(centre - s.laser.origin) + np.linalg.norm(centre - s.camera.position)) / C_LIGHT_M_PER_NS
    assert cal.direct_time_ns == pytest.approx(t_direct, rel=1e-12)
    np.testing.assert_allclose(cal.delays_ns, s.pmd.time_ns - t_direct, rtol=0, atol=1e-12)
    assert cal.measurements.shape == cal.intensity.shape == (199, 23, 2)


def test_calibration_measures_the_correlation_times_the_gain(small_rig):
    frames = 500
    cal = rig_sim.simulate_calibration(small_rig, frames=frames, seed=2, ambient=False)
    taps = TapModel.from_sensor(small_rig.settings.sensor)
    full_well = small_rig.settings.sensor.full_well_e
    c, n_pixels = expected_calibration(small_rig, cal)
    assert n_pixels == 64 and cal.patch_electrons == pytest.approx(full_well)
    expected = full_well * c / taps.gain_e_per_dn                           # DN
    sd = math.sqrt(taps.frame_variance_dn2(full_well) / frames / n_pixels)
    z = (cal.measurements.reshape(expected.shape) - expected) / sd
    assert np.abs(expected).max() > 1000 * sd                              # a strong signal ...
    assert abs((z**2).mean() - 1) < chi_square_band(z.size)                # ... seen with exactly the model noise
    assert np.abs(z).max() < 6
    zi = (cal.intensity - full_well / taps.gain_e_per_dn) / sd             # A + B: the whole full well
    assert abs((zi**2).mean() - 1) < chi_square_band(zi.size)
    assert not cal.saturated_fraction.any()


def test_calibration_with_ambient_keeps_the_taps_at_half_scale(small_rig):
    cal = rig_sim.simulate_calibration(small_rig, frames=500, seed=2, ambient=True)
    s = small_rig.settings
    taps = TapModel.from_sensor(s.sensor)
    r0, r1, c0, c1 = cal.patch
    ambient = ambient_electrons(small_rig) * vignetting(small_rig)[r0:r1, c0:c1]
    assert cal.patch_electrons == pytest.approx(float((s.sensor.full_well_e - ambient).mean()), rel=1e-12)
    sd = math.sqrt(taps.frame_variance_dn2(s.sensor.full_well_e) / 500 / 64)
    zi = (cal.intensity - s.sensor.full_well_e / taps.gain_e_per_dn) / sd
    assert abs((zi**2).mean() - 1) < chi_square_band(zi.size)


def test_calibration_is_reproducible_from_the_seed(small_rig):
    a = rig_sim.simulate_calibration(small_rig, frames=3, seed=9)
    b = rig_sim.simulate_calibration(small_rig, frames=3, seed=9)
    c = rig_sim.simulate_calibration(small_rig, frames=3, seed=10)
    np.testing.assert_array_equal(a.measurements, b.measurements)
    assert not np.array_equal(a.measurements, c.measurements)
