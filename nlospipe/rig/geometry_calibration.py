"""Geometry calibration from a TOML description: target images or measured points -> per-pixel wall map.

The geometry file (strictly validated; unknown keys are errors naming the key)::

    [target]                     # a dot grid lying flat on the wall
    rows = 5                     # dots per column
    cols = 7                     # dots per row
    spacing_m = 0.08
    radius_m = 0.024
    dark_dots = true             # dark dots on a bright board
    origin = [-0.24, 0.16, 0.0]  # world position of dot (0, 0) (top left as the camera sees it)
    col_axis = [1.0, 0.0, 0.0]   # world direction of increasing column
    row_axis = [0.0, -1.0, 0.0]  # world direction of increasing row

    [images]                     # paths relative to this file; .tif/.tiff or .npy
    wall = "wall.tif"            # the target on the wall: fixes the wall plane and the world frame
    views = ["view_0.tif"]       # the same target held at other poses (constrain the intrinsics)
    spot = "spot.tif"            # optional: the laser spot on the wall, inside the camera's view

    [intrinsics]
    estimate = "auto"            # auto, fixed, focal, focal_principal (auto: see camera_calibration)

    [measured]                   # alternative or addition: measured by hand
    wall_points = "points.npz"   # 'points' and 'normals', (height, width, 3), world frame, metres
    laser_spot = [-0.7, 0.0, 0.0]

Result arrays for the calibration store: ``wall_points``, ``wall_normals`` (height, width, 3),
and ``camera_position`` / ``laser_spot`` (3,) where they were estimated or measured.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from nlospipe.errors import NlosError, SettingsError
from nlospipe.progress import QUIET
from nlospipe.rig.config import Rig, Vec3
from nlospipe.rig.geometry import wall_map
from nlospipe.strict import field_spec, load_toml_dataclass


@dataclass(frozen=True, kw_only=True)
class TargetSection:
    """A dot-grid target lying on the wall (see module docstring)."""

    rows: int = field_spec(lo=2, hi=100)
    cols: int = field_spec(lo=2, hi=100)
    spacing_m: float = field_spec(unit="m", lo=0.0, hi=10.0, lo_open=True)
    radius_m: float = field_spec(unit="m", lo=0.0, hi=5.0, lo_open=True)
    dark_dots: bool = field_spec(True)
    origin: Vec3 = field_spec(unit="m", length=3)
    col_axis: Vec3 = field_spec((1.0, 0.0, 0.0), length=3)
    row_axis: Vec3 = field_spec((0.0, -1.0, 0.0), length=3)

    def __post_init__(self):
        if not 2 * self.radius_m < self.spacing_m:
            raise ValueError("dots must not touch: need 2 radius_m < spacing_m")


@dataclass(frozen=True, kw_only=True)
class ImagesSection:
    wall: str = field_spec(doc="image of the target on the wall")
    views: tuple[str, ...] = field_spec((), doc="images of the target at other poses")
    spot: Optional[str] = field_spec(None, doc="image of the laser spot on the wall")


@dataclass(frozen=True, kw_only=True)
class IntrinsicsSection:
    estimate: str = field_spec("auto", choices=("auto", "fixed", "focal", "focal_principal"))


@dataclass(frozen=True, kw_only=True)
class MeasuredSection:
    wall_points: Optional[str] = field_spec(None, doc=".npz with 'points' and 'normals' (height, width, 3)")
    laser_spot: Optional[Vec3] = field_spec(None, unit="m", length=3)


@dataclass(frozen=True, kw_only=True)
class GeometrySettings:
    target: Optional[TargetSection] = field_spec(None)
    images: Optional[ImagesSection] = field_spec(None)
    intrinsics: IntrinsicsSection = field_spec(IntrinsicsSection())
    measured: MeasuredSection = field_spec(MeasuredSection())

    def __post_init__(self):
        if (self.target is None) != (self.images is None):
            raise ValueError("[target] and [images] go together")
        if self.target is None and self.measured.wall_points is None and self.measured.laser_spot is None:
            raise ValueError("give [target] and [images], or [measured] wall_points / laser_spot")
        if self.target is not None and self.measured.wall_points is not None:
            raise ValueError("give either target images or measured wall_points, not both")


def load_geometry(path: str | Path) -> tuple[GeometrySettings, Path]:
    """Read and strictly validate a geometry file; returns the settings and its folder."""
    path = Path(path)
    return load_toml_dataclass(GeometrySettings, path, "geometry file"), path.parent


def check_geometry_file(path: str | Path) -> None:
    """Fail before any work when the geometry file, or a file it names, is missing or malformed."""
    settings, base = load_geometry(path)
    named = [settings.measured.wall_points]
    if settings.images is not None:
        named += [settings.images.wall, *settings.images.views, settings.images.spot]
    for name in filter(None, named):
        if not (base / name).is_file():
            raise NlosError(f"geometry file {str(path)!r} names {name!r}, which does not exist (looked for "
                            f"{str(base / name)!r}; names are relative to the geometry file)")


def read_image(path: Path) -> np.ndarray:
    """A 2-D float image from .tif/.tiff (tifffile) or .npy."""
    if not path.is_file():
        raise NlosError(f"image {str(path)!r} does not exist")
    try:
        if path.suffix.lower() in (".tif", ".tiff"):
            import tifffile

            image = tifffile.imread(path)
        elif path.suffix.lower() == ".npy":
            image = np.load(path)
        else:
            raise NlosError(f"image {str(path)!r}: use .tif, .tiff or .npy")
    except NlosError:
        raise
    except Exception as exc:
        raise NlosError(f"image {str(path)!r} cannot be read: {exc}") from exc
    image = np.asarray(image, float)
    if image.ndim != 2:
        raise NlosError(f"image {str(path)!r} must be a single-channel 2-D image, got shape {image.shape}")
    return image


@dataclass
class GeometryResult:
    arrays: dict
    metadata: dict


def _compare_with_rig(rig: Rig, points: np.ndarray) -> dict:
    nominal = wall_map(rig)
    diff = np.linalg.norm(points - nominal.points, axis=-1)[nominal.valid]
    diff = diff[np.isfinite(diff)]
    if not len(diff):
        return {}
    return {"wall_shift_vs_rig_median_mm": float(1000 * np.median(diff)),
            "wall_shift_vs_rig_max_mm": float(1000 * diff.max())}


def calibrate_geometry(rig: Rig, path: str | Path, progress=QUIET) -> GeometryResult:
    """Run the geometry calibration a geometry file describes (module docstring)."""
    from nlospipe.rig.camera_calibration import calibrate_camera, locate_spot
    from nlospipe.rig.camera_model import PinholeCamera, plane_wall_map
    from nlospipe.rig.targets import DotGrid, Placement, detect_dots

    settings, base = load_geometry(path)
    cam = rig.settings.camera
    shape = (cam.height_px, cam.width_px, 3)
    arrays: dict = {}
    meta: dict = {}
    if settings.target is not None:
        t = settings.target
        grid = DotGrid(t.rows, t.cols, t.spacing_m, t.radius_m)
        try:
            placement = Placement.make(t.origin, t.col_axis, t.row_axis)
        except ValueError as exc:
            raise SettingsError(f"geometry file {str(path)!r}: target: {exc}") from exc
        nominal = PinholeCamera.from_rig(rig)
        images = [read_image(base / settings.images.wall)] + [read_image(base / v) for v in settings.images.views]
        for name, image in zip([settings.images.wall, *settings.images.views], images):
            if image.shape != shape[:2]:
                raise NlosError(f"image {name!r} is {image.shape[1]} x {image.shape[0]} px; the rig's camera is "
                                f"{cam.width_px} x {cam.height_px}")
        detected = []
        for name, image in zip([settings.images.wall, *settings.images.views], images):
            try:
                detected.append(detect_dots(image, grid, t.dark_dots))
            except NlosError as exc:
                raise NlosError(f"{name}: {exc}") from exc
        estimate = None if settings.intrinsics.estimate == "auto" else settings.intrinsics.estimate
        result = calibrate_camera(nominal, grid, placement, detected[0], detected[1:], estimate)
        camera = result.camera
        points, normals = plane_wall_map(camera, placement.origin, placement.normal)
        arrays.update(wall_points=points, wall_normals=normals, camera_position=camera.centre)
        meta.update({
            "method": "target images",
            "images": 1 + len(settings.images.views),
            "dots_per_image": grid.rows * grid.cols,
            "intrinsics_estimated": result.estimate,
            "focal_px": camera.focal_px, "principal_px": list(camera.principal_px),
            "nominal_focal_px": nominal.focal_px,
            "rotation_world_to_camera": camera.rotation.tolist(),
            "camera_position_m": camera.centre.tolist(),
            "camera_shift_vs_rig_m": float(np.linalg.norm(camera.centre - nominal.centre)),
            "reprojection_rms_px": result.rms_px,
            "reprojection_rms_all_px": result.rms_all_px,
            "reprojection_max_px": result.max_px,
            "solver_success": result.success,
        } | _compare_with_rig(rig, points))
        progress.note(f"geometry: {meta['images']} target image(s), intrinsics '{result.estimate}': focal "
                      f"{camera.focal_px:.2f} px (rig {nominal.focal_px:.2f}), principal point "
                      f"({camera.principal_px[0]:.2f}, {camera.principal_px[1]:.2f}) px")
        progress.note(f"reprojection error: RMS {result.rms_all_px:.3f} px over all images "
                      f"(per image {', '.join(f'{r:.3f}' for r in result.rms_px)}), max {result.max_px:.3f} px")
        if not result.success:
            progress.note(f"note: the camera fit did not converge: {result.message}")
        if settings.images.spot:
            uv, spot = locate_spot(read_image(base / settings.images.spot), camera, placement.origin, placement.normal)
            arrays["laser_spot"] = spot
            meta.update(spot_image_uv=uv.tolist(), laser_spot_m=spot.tolist(),
                        laser_spot_shift_vs_rig_mm=float(
                            1000 * np.linalg.norm(spot - np.asarray(rig.settings.laser.spot))))
            progress.note(f"laser spot at image ({uv[0]:.2f}, {uv[1]:.2f}) px -> wall point "
                          f"({spot[0]:.4f}, {spot[1]:.4f}, {spot[2]:.4f}) m")
    if settings.measured.wall_points is not None:
        file = base / settings.measured.wall_points
        try:
            data = np.load(file)
            points, normals = np.asarray(data["points"], float), np.asarray(data["normals"], float)
        except (OSError, KeyError, ValueError) as exc:
            raise NlosError(f"measured wall_points {str(file)!r}: cannot read 'points' and 'normals': {exc}") from exc
        if points.shape != shape or normals.shape != shape:
            raise NlosError(f"measured wall_points {str(file)!r}: arrays must have shape {shape}")
        with np.errstate(invalid="ignore", divide="ignore"):
            normals = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
        arrays.update(wall_points=points, wall_normals=normals)
        meta.update({"method": "measured points", "wall_points_file": str(file)} | _compare_with_rig(rig, points))
        progress.note(f"geometry: measured wall points from {file}")
    if settings.measured.laser_spot is not None:
        arrays["laser_spot"] = np.asarray(settings.measured.laser_spot, float)
        meta.setdefault("method", "measured points")
        meta["laser_spot_m"] = list(settings.measured.laser_spot)
    return GeometryResult(arrays, meta)
