"""``simulate capture --from-transient``: PMD measurements of a transient store's light."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from nlospipe.errors import NlosError, SettingsError
from nlospipe.forward.correlation import correlation_for_rig
from nlospipe.forward.wall_patches import pixel_footprint_m, valid_pixels
from nlospipe.reconstruction.inputs import stored_wall_map
from nlospipe.rig.config import rig_from_dict
from nlospipe.simulator import from_transient
from nlospipe.simulator.from_transient import TransientInput, merged_rig, rebin, render_from_transient, signal_scale
from nlospipe.stages.simulate import SceneSettings, write_capture, write_capture_from_transient, write_true_transient
from nlospipe.stores.schema import OPTIONAL_ARRAYS
from nlospipe.stores.store import create_store, open_store


@pytest.fixture(scope="module")
def exact_transient(tmp_path_factory, small_rig):
    """The small rig's exact, noise-free transient of the letters scene (calibrated units)."""
    path = tmp_path_factory.mktemp("ft") / "t.zarr"
    return write_true_transient(small_rig, SceneSettings("letters", 1, seed=3), path)


def test_rebin_conserves_light_and_splits_a_bin_by_its_overlap():
    time_ns = np.array([0.05, 0.15, 0.25, 0.35])            # bins of 0.1 ns
    edges = np.array([0.0, 0.2, 0.4])
    values = np.array([[1.0, 2.0, 3.0, 4.0]])
    np.testing.assert_allclose(rebin(values, time_ns, edges), [[3.0, 7.0]])
    # a source bin straddling a target edge is split by length
    np.testing.assert_allclose(rebin(values, time_ns, np.array([0.0, 0.15, 0.4])), [[2.0, 8.0]])


def test_merged_rig_keeps_the_geometry_and_takes_the_sensor(small_rig, paper_rig):
    rig = merged_rig(small_rig.to_dict(), paper_rig)
    s, geometry, sensor = rig.settings, small_rig.settings, paper_rig.settings
    assert (s.camera, s.wall, s.volume) == (geometry.camera, geometry.wall, geometry.volume)
    assert (s.laser.origin, s.laser.spot) == (geometry.laser.origin, geometry.laser.spot)
    plain, sensor_plain = rig.to_dict(), paper_rig.to_dict()
    for section in ("pmd", "sensor", "ambient"):
        assert plain[section] == sensor_plain[section]
    assert s.laser.pulse_fwhm_ns == sensor.laser.pulse_fwhm_ns
    assert s.laser.optical_power_w == sensor.laser.optical_power_w


def test_signal_scale_keeps_electrons_and_gives_arbitrary_units_the_default():
    light = np.full((4, 10), 0.5)                           # 5 units per sample
    assert signal_scale(light, True, None) == 1.0
    assert signal_scale(light, False, None) == pytest.approx(from_transient.DEFAULT_SIGNAL_ELECTRONS / 5)
    assert signal_scale(light, True, 50.0) == pytest.approx(10.0)
    with pytest.raises(SettingsError, match="signal-electrons"):
        signal_scale(light, False, -1.0)
    with pytest.raises(SettingsError, match="no light"):
        signal_scale(np.zeros((4, 10)), False, None)


def test_a_single_arrival_reads_the_continuous_correlation_at_its_time(small_rig):
    """D_m = s c_m(t) for all the light in one bin at time t (the model of the module docstring)."""
    pmd = small_rig.settings.pmd
    time_ns = pmd.time_ns[40:80:4] + 0.07                     # off the rig's bin centres
    light = np.zeros((2, len(time_ns)))
    light[0, 3], light[1, 7] = 2.0, 5.0
    data = TransientInput(light, time_ns, np.array([[0, 1], [2, 0]]), np.zeros((2, 3)),
                          np.tile([0.0, 0.0, 1.0], (2, 1)))
    rendered = render_from_transient(small_rig, data, 10.0, ambient=False)
    c = correlation_for_rig(small_rig).sample(time_ns)
    np.testing.assert_allclose(rendered.difference_e[0], 20.0 * c[:, 3])
    np.testing.assert_allclose(rendered.difference_e[1], 50.0 * c[:, 7])
    np.testing.assert_allclose(rendered.signal_e, [20.0, 50.0])
    np.testing.assert_allclose(rendered.transient.sum(axis=1), [20.0, 50.0])
    np.testing.assert_array_equal(rendered.ambient_e, 0.0)


def test_light_outside_the_rig_window_is_refused(small_rig):
    pmd = small_rig.settings.pmd
    time_ns = np.array([pmd.time_ns[-1] + 1.0, pmd.time_ns[-1] + 2.0])
    data = TransientInput(np.ones((1, 2)), time_ns, np.array([[0, 0]]), np.zeros((1, 3)), np.array([[0, 0, 1.0]]))
    with pytest.raises(SettingsError, match="outside the rig's time window"):
        render_from_transient(small_rig, data, 1.0, ambient=False)


def test_our_own_transient_measured_again_gives_the_simulators_signals(small_rig):
    """The simulator's exact transient (rig bins) through from-transient gives the mean PMD signals the
    simulator computes from 10 sub-bins per bin, up to sampling c at bin centres (measured 1.3 %)."""
    from nlospipe.simulator.rig_sim import render_scene

    rendered = render_scene(small_rig, "letters", 3)
    data = TransientInput(rendered.transient, small_rig.settings.pmd.time_ns, rendered.pixel_index,
                          rendered.wall_points, rendered.wall_normals)
    again = render_from_transient(small_rig, data, 1.0, ambient=True)
    error = np.linalg.norm(again.difference_e - rendered.difference_e) / np.linalg.norm(rendered.difference_e)
    assert error < 0.03
    np.testing.assert_allclose(again.signal_e, rendered.signal_e, rtol=1e-9)
    np.testing.assert_allclose(again.ambient_e, rendered.ambient_e, rtol=1e-12)
    np.testing.assert_allclose(again.transient, rendered.transient, rtol=1e-5, atol=1e-9)


def test_the_capture_of_a_transient_has_its_rig_pixels_truth_and_wall_map(tmp_path, small_rig, exact_transient):
    direct = write_capture(small_rig, SceneSettings("letters", 10, seed=3), tmp_path / "direct.zarr")
    measured = write_capture_from_transient(small_rig, exact_transient, 10, 3, tmp_path / "again.zarr")
    a, b = open_store(direct, "capture"), open_store(measured, "capture", verify=True)
    assert a.rig == b.rig | {"name": a.rig["name"], "description": a.rig["description"]}
    np.testing.assert_array_equal(a.array("valid"), b.array("valid"))
    assert b.record["inputs"][0]["id"] == open_store(exact_transient).id
    assert b.metadata["calibrated_units"] is True and b.metadata["signal_scale_e_per_unit"] == 1.0
    for name in ("depth_m", "albedo", "coverage", "occupancy", "transient"):
        np.testing.assert_allclose(b.array(f"truth/{name}"), a.array(f"truth/{name}"), rtol=1e-5, atol=1e-6)
    # the wall map is the transient's samples
    wall = stored_wall_map(rig_from_dict(b.rig), b)
    t = open_store(exact_transient, "transient")
    index = t.array("pixel_index")
    np.testing.assert_allclose(wall.points[index[:, 0], index[:, 1]], t.array("wall_points"))


def test_reconstruct_uses_the_capture_wall_map_not_the_pinhole(tmp_path, small_rig, exact_transient):
    """Moving the transient's wall samples moves the patches reconstruct models."""
    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem
    from nlospipe.stages.simulate import write_true_calibration

    t = open_store(exact_transient, "transient")
    moved = tmp_path / "moved.zarr"
    shift = np.array([0.01, -0.02, 0.0])
    with create_store(moved, "transient", rig=t.rig, settings={}, metadata=t.metadata) as out:
        for name in ("transient", "time_ns", "wall_normals", "pixel_index"):
            out.put(name, t.array(name))
        out.put("wall_points", t.array("wall_points") + shift)
    capture = write_capture_from_transient(small_rig, moved, 20, 0, tmp_path / "c.zarr")
    calibration = write_true_calibration(rig_from_dict(open_store(capture).rig), tmp_path / "cal.zarr")
    settings = replace(ReconstructSettings(), pixel_bin=1)
    problem = load_problem(capture, calibration, settings)
    nominal = valid_pixels(small_rig)[1]
    np.testing.assert_allclose(problem.patches.points, nominal + shift, atol=1e-9)


def test_masked_or_rigless_transients_are_refused(tmp_path, small_rig, exact_transient):
    t = open_store(exact_transient, "transient")
    masked = tmp_path / "masked.zarr"
    with create_store(masked, "transient", rig=t.rig, settings={}, metadata=t.metadata,
                      extra_specs=OPTIONAL_ARRAYS["transient"]) as out:
        for name in ("transient", "time_ns", "wall_points", "wall_normals", "pixel_index"):
            out.put(name, t.array(name))
        flags = np.zeros(len(t.array("pixel_index")), bool)
        flags[0] = True
        out.put("masked", flags)
    with pytest.raises(NlosError, match="masked samples"):
        write_capture_from_transient(small_rig, masked, 10, 0, tmp_path / "c.zarr")
    assert not (tmp_path / "c.zarr").exists()


def test_a_calibrated_transient_is_rescaled_to_the_sensor_rigs_radiometry(tmp_path, small_rig, exact_transient):
    """Review finding: electrons of the transient's rig were kept under a sensor rig of other power."""
    from nlospipe.rig.config import load_rig

    text = small_rig.base_dir.joinpath("small.toml").read_text()
    text = text.replace("optical_power_w = 0.75", "optical_power_w = 0.375").replace(
        '"../correlation/', f'"{small_rig.base_dir.parent / "correlation"}/')
    half = tmp_path / "half.toml"
    half.write_text(text)
    same = write_capture_from_transient(small_rig, exact_transient, 10, 0, tmp_path / "same.zarr")
    dim = write_capture_from_transient(load_rig(half), exact_transient, 10, 0, tmp_path / "dim.zarr")
    a, b = open_store(same).metadata, open_store(dim).metadata
    assert b["mean_signal_electrons"] == pytest.approx(0.5 * a["mean_signal_electrons"], rel=1e-6)
    assert b["signal_scale_e_per_unit"] == pytest.approx(0.5)


def test_the_pixel_footprint_falls_back_to_vertical_neighbours_and_refuses_none(small_rig):
    from nlospipe.rig.geometry import WallMap, wall_map

    full = wall_map(small_rig)
    points = full.points.copy()
    points[:, 1::2] = np.nan                     # every other column has no wall point
    vertical = pixel_footprint_m(small_rig, WallMap(points, full.normals, full.valid))
    kept = full.points[:, ::2]
    assert vertical == pytest.approx(np.median(np.linalg.norm(np.diff(kept, axis=0), axis=-1)), rel=1e-6)
    lonely = np.full_like(full.points, np.nan)
    lonely[0, 0] = full.points[0, 0]
    with pytest.raises(NlosError, match="--pixel-bin"):
        pixel_footprint_m(small_rig, WallMap(lonely, full.normals, full.valid))
