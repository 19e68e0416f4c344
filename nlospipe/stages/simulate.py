"""Store-level simulation: write ``capture``, ``calibration_capture``, ``transient`` and ``calibration`` stores."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from nlospipe import strict
from nlospipe.errors import NlosError, SettingsError
from nlospipe.forward.correlation import true_correlation_matrix
from nlospipe.forward.radiometry import ambient_electrons, signal_constant
from nlospipe.forward.taps import TapModel
from nlospipe.progress import QUIET
from nlospipe.rig.config import Rig, rig_from_dict
from nlospipe.rig.geometry import volume_grid
from nlospipe.scenes.catalog import SCENES
from nlospipe.simulator import rig_sim
from nlospipe.simulator.noise import EXACT_FRAMES
from nlospipe.stores.schema import OPTIONAL_ARRAYS
from nlospipe.stores.store import check_output_path, create_store, open_store


@dataclass(frozen=True)
class SceneSettings:
    """What is simulated: ``scene`` name, noise ``seed``, ``frames`` averaged, ``ambient`` light on/off,
    ``samples_per_voxel`` surface samples per voxel edge (sub-voxel sampling of the continuous surfaces)."""

    scene: str = strict.field_spec(choices=SCENES, doc="hidden scene")
    frames: int = strict.field_spec(lo=1, doc="frames averaged per measurement")
    seed: int = strict.field_spec(0, doc="random seed of the noise and the surface sampling")
    ambient: bool = strict.field_spec(True, doc="ambient room light on or off")
    samples_per_voxel: int = strict.field_spec(4, lo=1, doc="surface samples per voxel edge")

    def __post_init__(self):
        strict.check_fields(self)


def _rig_metadata(rig: Rig) -> dict:
    taps = TapModel.from_sensor(rig.settings.sensor)
    return {
        "grid": volume_grid(rig).to_dict(),
        "signal_constant_e_m2": signal_constant(rig),
        "ambient_electrons_on_axis": ambient_electrons(rig),
        "gain_e_per_dn": taps.gain_e_per_dn,
        "full_scale_dn": taps.full_scale_dn,
    }


def _render(rig: Rig, settings: SceneSettings, progress, with_measurements: bool = True):
    n_pixels = int(np.count_nonzero(rig_sim.wall_map(rig).valid))
    with progress.task(f"rendering {settings.scene}", total=n_pixels) as advance:
        return rig_sim.render_scene(rig, settings.scene, settings.seed, settings.samples_per_voxel,
                                    settings.ambient, with_measurements, advance)


def _put_truth(out, rendered) -> None:
    for name in ("depth_m", "albedo", "coverage", "occupancy"):
        out.put(f"truth/{name}", rendered.truth[name])
    out.put("truth/transient", rendered.transient)


def _put_measurements(out, capture, rig: Rig) -> None:
    """The required arrays of a ``capture`` store from a :class:`~nlospipe.simulator.rig_sim.SimulatedCapture`."""
    out.put("measurements", capture.measurements)
    out.put("variance", capture.variance)
    out.put("saturated", capture.saturated)
    out.put("valid", capture.valid)
    out.put("frequencies_mhz", rig.settings.pmd.frequencies_mhz)
    out.put("phases_deg", rig.settings.pmd.phases_deg)


def write_capture(rig: Rig, settings: SceneSettings, output: str | Path, overwrite: bool = False,
                  progress=QUIET) -> Path:
    """Simulate a noisy PMD capture of a scene and write it, with ground truth, as a ``capture`` store."""
    output = check_output_path(output, overwrite, kind="capture")
    rendered = _render(rig, settings, progress)
    n_freq = len(rig.settings.pmd.frequencies_mhz)
    with progress.task(f"reading out {settings.frames} frames", total=n_freq) as advance:
        capture = rig_sim.add_noise(rig, rendered, settings.frames, settings.seed, progress=advance)
    metadata = _rig_metadata(rig) | {
        "source": "simulator",
        "noise_model": "per-frame" if settings.frames <= EXACT_FRAMES else "aggregated",
        "frames": settings.frames,
        "integration_time_ms": rig.settings.sensor.integration_time_ms,
        "surface_samples": rendered.sample_count,
        "mean_signal_electrons": float(rendered.signal_e.mean()),
        "mean_ambient_electrons": float(rendered.ambient_e.mean()),
    }
    with create_store(output, "capture", rig=rig.to_dict(), settings=asdict(settings), metadata=metadata,
                      overwrite=overwrite) as out:
        _put_measurements(out, capture, rig)
        _put_truth(out, rendered)
    return output


def write_capture_from_transient(sensor_rig: Rig, transient_path: str | Path, frames: int, seed: int,
                                 output: str | Path, ambient: bool = True, signal_electrons: float | None = None,
                                 overwrite: bool = False, progress=QUIET) -> Path:
    """PMD measurements ``h = C i`` of a transient store's light (an imported render, for example)
    through ``sensor_rig``'s sensor and noise model, as a ``capture`` store
    (:mod:`nlospipe.simulator.from_transient`).

    The capture's rig is the transient's geometry with the sensor rig's PMD, sensor, laser source
    and ambient sections (:func:`~nlospipe.simulator.from_transient.merged_rig`); calibrate and
    reconstruct it with that rig (``--rig CAPTURE.zarr``). It holds the transient's wall samples as
    its measured wall map (``wall_points``, ``wall_normals``) and the transient's ``truth/`` maps.
    """
    from nlospipe.simulator import from_transient

    if not (isinstance(frames, int) and frames >= 1):
        raise SettingsError(f"frames: {frames} is out of range (must be >= 1)")
    output = check_output_path(output, overwrite, [transient_path], kind="capture")
    source = open_store(transient_path, "transient")
    if not source.rig:
        raise NlosError(f"transient store {str(source.path)!r} records no rig, so its geometry is unknown")
    rig = from_transient.merged_rig(source.rig, sensor_rig)
    calibrated = bool(source.metadata.get("calibrated_units", True))
    data = from_transient.TransientInput(source.array("transient"), source.array("time_ns"),
                                         source.array("pixel_index"), source.array("wall_points"),
                                         source.array("wall_normals"))
    if source.has("masked") and source.array("masked").any():
        raise NlosError(f"{str(source.path)!r} has masked samples (prefactor could not recover them); their "
                        f"transients are not light and cannot be measured again")
    scale = from_transient.signal_scale(data.transient, calibrated, signal_electrons)
    if calibrated and signal_electrons is None:
        # electrons under the transient's own rig and exposure -> under the sensor rig's radiometry
        scale *= from_transient.radiometric_ratio(rig_from_dict(source.rig), rig, source.metadata)
    truth = {name: source.array(f"truth/{name}") for name in ("depth_m", "albedo", "coverage", "occupancy")
             if source.has(f"truth/{name}")}
    rendered = from_transient.render_from_transient(rig, data, scale, ambient, truth)
    n_freq = len(rig.settings.pmd.frequencies_mhz)
    with progress.task(f"reading out {frames} frames", total=n_freq) as advance:
        capture = rig_sim.add_noise(rig, rendered, frames, seed, progress=advance)
    metadata = _rig_metadata(rig) | {
        "source": "transient store seen through a rig's PMD sensor (simulate capture --from-transient)",
        "from_transient": str(Path(source.path).resolve()),
        "sensor_rig": sensor_rig.settings.name,
        "noise_model": "per-frame" if frames <= EXACT_FRAMES else "aggregated",
        "frames": frames,
        "integration_time_ms": rig.settings.sensor.integration_time_ms,
        "signal_scale_e_per_unit": scale,
        "calibrated_units": calibrated and signal_electrons is None,
        "mean_signal_electrons": float(rendered.signal_e.mean()),
        "mean_ambient_electrons": float(rendered.ambient_e.mean()),
    }
    settings = {"from_transient": str(source.path), "frames": frames, "seed": seed, "ambient": ambient,
                "signal_electrons": signal_electrons}
    cam = rig.settings.camera
    wall_points = np.full((cam.height_px, cam.width_px, 3), np.nan)
    wall_normals = np.full((cam.height_px, cam.width_px, 3), np.nan)
    rows, cols = rendered.pixel_index[:, 0], rendered.pixel_index[:, 1]
    wall_points[rows, cols], wall_normals[rows, cols] = rendered.wall_points, rendered.wall_normals
    with create_store(output, "capture", rig=rig.to_dict(), settings=settings, inputs=[source], metadata=metadata,
                      overwrite=overwrite, extra_specs=OPTIONAL_ARRAYS["capture"]) as out:
        _put_measurements(out, capture, rig)
        out.put("wall_points", wall_points)
        out.put("wall_normals", wall_normals)
        for name, values in truth.items():
            out.put(f"truth/{name}", values)
        out.put("truth/transient", rendered.transient)
    return output


def write_calibration_capture(rig: Rig, frames: int, seed: int, output: str | Path, ambient: bool = True,
                              overwrite: bool = False, progress=QUIET) -> Path:
    """Simulate the calibration delay sweep and write a ``calibration_capture`` store."""
    if not (isinstance(frames, int) and frames >= 1):  # before the output is touched
        raise SettingsError(f"frames: {frames} is out of range (must be >= 1)")
    output = check_output_path(output, overwrite, kind="calibration_capture")
    with progress.task(f"delay sweep, {frames} frames", total=rig.settings.pmd.time_bins) as advance:
        cal = rig_sim.simulate_calibration(rig, frames, seed, ambient, progress=advance)
    metadata = _rig_metadata(rig) | {
        "source": "simulator",
        "frames": frames,
        "direct_time_ns": cal.direct_time_ns,
        "patch_rows": list(cal.patch[:2]),
        "patch_cols": list(cal.patch[2:]),
        "patch_signal_electrons": cal.patch_electrons,
    }
    settings = {"frames": frames, "seed": seed, "ambient": ambient}
    with create_store(output, "calibration_capture", rig=rig.to_dict(), settings=settings, metadata=metadata,
                      overwrite=overwrite, extra_specs=OPTIONAL_ARRAYS["calibration_capture"]) as out:
        out.put("measurements", cal.measurements)
        out.put("intensity", cal.intensity)
        out.put("saturated_fraction", cal.saturated_fraction)
        out.put("ambient_intensity", cal.ambient_intensity)
        out.put("delays_ns", cal.delays_ns)
        out.put("frequencies_mhz", rig.settings.pmd.frequencies_mhz)
        out.put("phases_deg", rig.settings.pmd.phases_deg)
    return output


def write_true_transient(rig: Rig, settings: SceneSettings, output: str | Path, overwrite: bool = False,
                         progress=QUIET) -> Path:
    """Write the noise-free transient of a scene as a ``transient`` store (for developing reconstruct).

    The transient is exact: it has no frames and no noise, and ambient light (unmodulated) never
    enters it, so ``settings.frames`` and ``settings.ambient`` play no part and are not recorded;
    the record's settings are ``scene``, ``seed`` and ``samples_per_voxel``, and its metadata says
    ``method: "exact"`` (what ``reconstruct`` reads to tell it from a pre-factored transient).
    """
    output = check_output_path(output, overwrite, kind="transient")
    rendered = _render(rig, settings, progress, with_measurements=False)
    metadata = _rig_metadata(rig) | {"source": "simulator (exact, noise-free)", "method": "exact"}
    recorded = {"scene": settings.scene, "seed": settings.seed, "samples_per_voxel": settings.samples_per_voxel}
    with create_store(output, "transient", rig=rig.to_dict(), settings=recorded, metadata=metadata,
                      overwrite=overwrite) as out:
        out.put("transient", rendered.transient)
        out.put("time_ns", rig.settings.pmd.time_ns)
        out.put("wall_points", rendered.wall_points)
        out.put("wall_normals", rendered.wall_normals)
        out.put("pixel_index", rendered.pixel_index)
        _put_truth(out, rendered)
    return output


def write_true_calibration(rig: Rig, output: str | Path, overwrite: bool = False) -> Path:
    """Write the simulator's exact binned correlation matrix as a ``calibration`` store."""
    output = check_output_path(output, overwrite, kind="calibration")
    pmd = rig.settings.pmd
    metadata = _rig_metadata(rig) | {"source": "simulator (exact)", "model": pmd.correlation}
    with create_store(output, "calibration", rig=rig.to_dict(), settings={"model": pmd.correlation},
                      metadata=metadata, overwrite=overwrite) as out:
        out.put("correlation", true_correlation_matrix(rig))
        out.put("frequencies_mhz", pmd.frequencies_mhz)
        out.put("phases_deg", pmd.phases_deg)
        out.put("time_ns", pmd.time_ns)
    return output
