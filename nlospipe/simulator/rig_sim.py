"""The simulated rig: PMD captures, calibration delay sweeps and exact transients (arrays only, no I/O).

See ``docs/simulator.md`` for the physics and its derivation. All functions are pure
given a seed: frequency ``f`` of a capture draws its noise from
``streams.stream(seed, CAPTURE_NOISE, f)`` (:mod:`nlospipe.streams`), so any subset of frequencies can be
re-simulated identically (a resumed capture equals an uninterrupted one).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe import streams
from nlospipe.errors import SettingsError
from nlospipe.forward.correlation import OVERSAMPLE, correlation_for_rig
from nlospipe.forward.radiometry import ambient_electrons, signal_constant, vignetting
from nlospipe.forward.taps import TapModel
from nlospipe.rig.calibration_patch import calibration_patch
from nlospipe.rig.config import Rig
from nlospipe.rig.geometry import laser_spot_normal, volume_grid, wall_map
from nlospipe.scenes.catalog import build_scene
from nlospipe.scenes.surfaces import SurfaceSamples
from nlospipe.scenes.truth import ground_truth
from nlospipe.simulator.noise import read_out
from nlospipe.simulator.render import FineBins, RenderGeometry, render

CALIBRATION_PATCH_PX = 8
"""Side of the square pixel region, at the image centre, that the calibration averages."""


@dataclass
class RenderedScene:
    """Noise-free quantities of a scene seen through a rig (valid pixels in row-major order)."""

    pixel_index: np.ndarray      # (N, 2) int, (row, column)
    wall_points: np.ndarray      # (N, 3) m
    wall_normals: np.ndarray     # (N, 3)
    transient: np.ndarray        # (N, T) electrons per frame per bin
    difference_e: np.ndarray | None  # (N, M) electrons per frame: mean D of each measurement
    signal_e: np.ndarray         # (N,) signal electrons per frame
    ambient_e: np.ndarray        # (N,) ambient electrons per frame
    truth: dict
    sample_count: int


def _check_scene_frame(rig: Rig) -> None:
    normal = np.asarray(rig.settings.wall.normal, float)
    if not np.allclose(normal / np.linalg.norm(normal), (0.0, 0.0, 1.0), atol=1e-9):
        raise SettingsError("the simulator's scenes assume wall.normal = [0, 0, 1] (depth along +z)")


def scene_samples(rig: Rig, scene: str, seed: int, samples_per_voxel: int) -> tuple[list, SurfaceSamples]:
    """The scene's surfaces and their stratified samples at ``voxel / samples_per_voxel`` spacing."""
    _check_scene_frame(rig)
    volume = rig.settings.volume
    surfaces = build_scene(scene, volume.min_corner, volume.max_corner, seed)
    spacing = volume.voxel_size_m / samples_per_voxel
    rng = streams.stream(seed, streams.SURFACE_SAMPLES)
    normal = np.asarray(rig.settings.wall.normal, float)
    return surfaces, SurfaceSamples.concatenate([s.sample(spacing, rng, normal) for s in surfaces])


def fine_bins(rig: Rig) -> FineBins:
    pmd = rig.settings.pmd
    return FineBins(pmd.time_start_ns, pmd.time_step_ns, pmd.time_bins, OVERSAMPLE)


def render_scene(rig: Rig, scene: str, seed: int = 0, samples_per_voxel: int = 4, ambient: bool = True,
                 with_measurements: bool = True, progress=None) -> RenderedScene:
    """Render ``scene`` through ``rig``: exact transient, mean PMD signals, ground truth."""
    if samples_per_voxel < 1:
        raise SettingsError("samples_per_voxel must be at least 1")
    surfaces, samples = scene_samples(rig, scene, seed, samples_per_voxel)
    wall = wall_map(rig)
    gain = vignetting(rig)[wall.valid]
    s = rig.settings
    geom = RenderGeometry(wall.valid_points(), wall.valid_normals(), gain, np.asarray(s.laser.origin, float),
                          np.asarray(s.laser.spot, float), laser_spot_normal(rig), np.asarray(s.camera.position, float))
    bins = fine_bins(rig)
    correlation_fine = correlation_for_rig(rig).sample(bins.fine_centres_ns()) if with_measurements else None
    transient, difference, signal = render(geom, samples, signal_constant(rig), bins, correlation_fine, progress)
    ambient_e = gain * ambient_electrons(rig) if ambient else np.zeros_like(gain)
    rows, cols = np.nonzero(wall.valid)
    truth = ground_truth(surfaces, volume_grid(rig), seed)
    return RenderedScene(np.stack([rows, cols], axis=1).astype(np.int32), geom.wall_points, geom.wall_normals,
                         transient, difference, signal, ambient_e, truth, samples.count)


@dataclass
class SimulatedCapture:
    """A noisy capture: arrays in the layout of a ``capture`` store."""

    measurements: np.ndarray     # (H, W, F, P) float32 DN
    variance: np.ndarray         # (H, W, F, P) float32 DN^2
    saturated: np.ndarray        # (H, W, F, P) bool
    valid: np.ndarray            # (H, W) bool
    rendered: RenderedScene


def add_noise(rig: Rig, rendered: RenderedScene, frames: int, seed: int,
              frequency_indices=None, progress=None) -> SimulatedCapture:
    """Draw the noisy, averaged PMD measurements of a rendered scene, frequency by frequency."""
    if frames < 1:
        raise SettingsError(f"frames: {frames} is out of range (must be >= 1)")
    pmd = rig.settings.pmd
    cam = rig.settings.camera
    n_freq, n_phase = len(pmd.frequencies_mhz), len(pmd.phases_deg)
    taps = TapModel.from_sensor(rig.settings.sensor)
    shape = (cam.height_px, cam.width_px, n_freq, n_phase)
    measurements = np.zeros(shape, np.float32)
    variance = np.zeros(shape, np.float32)
    saturated = np.zeros(shape, bool)
    rows, cols = rendered.pixel_index[:, 0], rendered.pixel_index[:, 1]
    total = (rendered.signal_e + rendered.ambient_e)[:, None]
    indices = range(n_freq) if frequency_indices is None else frequency_indices
    for f in indices:
        rng = streams.stream(seed, streams.CAPTURE_NOISE, f)
        diff_e = rendered.difference_e[:, f * n_phase:(f + 1) * n_phase]
        mean, _, var, sat = read_out(np.broadcast_to(total, diff_e.shape), diff_e, frames, taps, rng)
        measurements[rows, cols, f] = mean
        variance[rows, cols, f] = var
        saturated[rows, cols, f] = sat
        if progress is not None:
            progress(1)
    valid = np.zeros((cam.height_px, cam.width_px), bool)
    valid[rows, cols] = True
    return SimulatedCapture(measurements, variance, saturated, valid, rendered)


@dataclass
class SimulatedCalibration:
    """A delay sweep of a directly lit wall patch, in the layout of a ``calibration_capture`` store."""

    measurements: np.ndarray         # (delay, F, P) DN, mean over the patch
    intensity: np.ndarray            # (delay, F, P) DN, mean of A + B over the patch
    saturated_fraction: np.ndarray   # (delay, F, P)
    delays_ns: np.ndarray            # (delay,)
    direct_time_ns: float            # path time laser -> patch centre -> camera
    patch: tuple[int, int, int, int]  # row0, row1, col0, col1 (half-open)
    patch_electrons: float           # signal electrons per frame per pixel
    ambient_intensity: np.ndarray | None = None  # (F, P) DN, laser-off mean of A + B over the patch


def simulate_calibration(rig: Rig, frames: int, seed: int = 0, ambient: bool = True,
                         patch_px: int = CALIBRATION_PATCH_PX, progress=None) -> SimulatedCalibration:
    """Simulate the calibration capture: the laser lights a wall patch in the camera's view directly.

    The source is delayed electronically by ``delta_k = t_k - t_direct`` for each rig time
    bin ``t_k``, so light from patch pixel ``p`` arrives at ``t_direct,p + delta_k``
    (``t_direct,p`` is that pixel's exact laser -> wall -> camera time). A neutral-density
    attenuation sets the direct signal so that each tap sits at half of full scale
    (signal + ambient = full well electrons per frame). Noise as in :func:`add_noise`.

    A laser-off reading of the same patch and frames (ambient light only, noise stream
    ``streams.stream(seed, CALIBRATION_DARK)``) gives ``ambient_intensity``, the level that
    calibration subtracts from ``intensity`` to get the signal electrons.
    """
    if frames < 1:
        raise SettingsError(f"frames: {frames} is out of range (must be >= 1)")
    s = rig.settings
    patch = calibration_patch(rig, patch_px)
    (r0, r1), (c0, c1) = patch.rows, patch.cols
    inside = patch.inside
    direct_ns, direct_centre_ns = patch.direct_ns, patch.direct_centre_ns
    region = (slice(r0, r1), slice(c0, c1))
    time_ns = s.pmd.time_ns
    delays_ns = time_ns - direct_centre_ns
    taps = TapModel.from_sensor(s.sensor)
    ambient_e = ambient_electrons(rig) * vignetting(rig)[region][inside] if ambient else np.zeros(len(direct_ns))
    signal_e = np.maximum(s.sensor.full_well_e - ambient_e, 0.0)
    correlation = correlation_for_rig(rig)
    n_freq, n_phase = len(s.pmd.frequencies_mhz), len(s.pmd.phases_deg)
    out = np.zeros((3, len(delays_ns), n_freq * n_phase))
    for k, delay in enumerate(delays_ns):
        rng = streams.stream(seed, streams.CALIBRATION_NOISE, k)
        c = correlation.sample(direct_ns + delay).T                   # (pixels, M)
        total = np.broadcast_to((signal_e + ambient_e)[:, None], c.shape)
        diff, intensity, _, sat = read_out(total, signal_e[:, None] * c, frames, taps, rng)
        out[:, k] = diff.mean(axis=0), intensity.mean(axis=0), sat.mean(axis=0)
        if progress is not None:
            progress(1)
    shape = (len(delays_ns), n_freq, n_phase)
    rng = streams.stream(seed, streams.CALIBRATION_DARK)
    dark_total = np.broadcast_to(ambient_e[:, None], (len(direct_ns), n_freq * n_phase))
    _, dark, _, _ = read_out(dark_total, np.zeros(dark_total.shape), frames, taps, rng)
    return SimulatedCalibration(out[0].reshape(shape), out[1].reshape(shape), out[2].reshape(shape), delays_ns,
                                direct_centre_ns, (r0, r1, c0, c1), float(signal_e.mean()),
                                dark.mean(axis=0).reshape(n_freq, n_phase))
