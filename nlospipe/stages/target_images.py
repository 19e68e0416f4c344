"""Write synthetic calibration-target images for a rig (``nlospipe simulate target``).

The "true" camera is the rig's nominal camera perturbed by a seeded, small error (focal length
by up to +-2 %, principal point by up to +-1 px, orientation by up to 0.3 degrees about each
axis, position by up to 2 cm on each axis), standing in for a rig file that is only measured
roughly. The folder gets ``wall.tif`` (a dot grid flat on the wall, centred where the camera
looks), ``view_<k>.tif`` (the board tilted and lifted towards the camera), ``spot.tif`` when
the spot is inside the view, ``geometry.toml`` for ``nlospipe calibrate --geometry`` and
``truth.npz`` (the true camera and its per-pixel wall points, for checking the calibration).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlospipe import strict
from nlospipe.errors import NlosError, OutputExistsError
from nlospipe.rig.config import Rig
from nlospipe.stores.file_set import write_file_set

MIN_DOT_PX = 2.5
"""Smallest dot diameter in pixels that the detector handles."""


@dataclass(frozen=True)
class TargetImageSettings:
    """``rows`` x ``cols`` dots filling ``fill`` of the view's width; ``views`` extra board poses;
    ``noise`` image noise (the board is 0.9, dots 0.1); ``perturb`` the true camera; ``spot``
    world point of a laser spot to image (None: the rig's spot if it is in view)."""

    rows: int = strict.field_spec(5, lo=2, doc="dots per column of the grid")
    cols: int = strict.field_spec(7, lo=2, doc="dots per row of the grid")
    fill: float = strict.field_spec(0.6, lo=0.1, hi=0.95, doc="fraction of the view's width the grid spans")
    views: int = strict.field_spec(3, lo=0, doc="extra images of the board tilted towards the camera")
    noise: float = strict.field_spec(0.01, lo=0.0, doc="image noise (board 0.9, dots 0.1)")
    seed: int = strict.field_spec(0, doc="seed of the perturbed camera and the image noise")
    perturb: bool = strict.field_spec(True, doc="true camera = the rig's perturbed slightly, or exact")
    spot: tuple[float, float, float] | None = strict.field_spec(None, unit="m", length=3,
                                                                doc="world point of a laser spot to image")

    def __post_init__(self):
        strict.check_fields(self)


def true_camera(rig: Rig, seed: int, perturb: bool = True):
    """The nominal camera, perturbed from ``default_rng([seed, 9])`` (module docstring)."""
    from scipy.spatial.transform import Rotation

    from nlospipe.rig.camera_model import PinholeCamera

    nominal = PinholeCamera.from_rig(rig)
    if not perturb:
        return nominal
    rng = np.random.default_rng([seed, 9])
    rotation = Rotation.from_rotvec(np.radians(rng.uniform(-0.3, 0.3, 3))).as_matrix() @ nominal.rotation
    principal = (nominal.principal_px[0] + rng.uniform(-1, 1), nominal.principal_px[1] + rng.uniform(-1, 1))
    return PinholeCamera(nominal.focal_px * (1 + rng.uniform(-0.02, 0.02)), principal, rotation,
                         nominal.centre + rng.uniform(-0.02, 0.02, 3), nominal.width_px, nominal.height_px)


def write_target_images(rig: Rig, folder: str | Path, settings: TargetImageSettings = TargetImageSettings(),
                        overwrite: bool = False) -> dict:
    """Render the images and write them with ``geometry.toml`` and ``truth.npz``; returns file paths.
    The files are written into a hidden folder first and swapped in all together
    (:mod:`nlospipe.stores.file_set`), so an interrupted run leaves ``folder`` as it was."""
    from nlospipe.rig.targets import DotGrid, Placement

    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()) and not overwrite:
        raise OutputExistsError(f"output folder {str(folder)!r} is not empty; pass --overwrite to write into it")
    from nlospipe.rig.geometry import wall_map

    wall = rig.settings.wall
    nominal = wall_map(rig)
    wall_map_points = nominal.points[nominal.valid]
    normal = np.asarray(wall.normal, float) / np.linalg.norm(wall.normal)
    cam = rig.settings.camera
    right = np.cross(np.asarray(cam.up, float), normal)
    if np.linalg.norm(right) < 1e-9:
        raise NlosError("camera.up is parallel to the wall normal; cannot orient the target")
    col_axis = right / np.linalg.norm(right)
    row_axis = -np.cross(normal, col_axis)               # down the wall, as image rows run
    extent = wall_map_points @ col_axis
    width = float(extent.max() - extent.min())
    spacing = settings.fill * width / (settings.cols - 1)
    radius = 0.3 * spacing
    footprint = width / cam.width_px
    if 2 * radius / footprint < MIN_DOT_PX:
        raise NlosError(f"dots would be {2 * radius / footprint:.1f} px across (< {MIN_DOT_PX}); use fewer --cols")
    grid = DotGrid(settings.rows, settings.cols, spacing, radius)
    centre = np.asarray(cam.look_at, float)
    centre = centre - ((centre - np.asarray(wall.origin, float)) @ normal) * normal
    origin = centre - 0.5 * (settings.cols - 1) * spacing * col_axis - 0.5 * (settings.rows - 1) * spacing * row_axis
    placement = Placement.make(origin, col_axis, row_axis)
    camera = true_camera(rig, settings.seed, settings.perturb)
    return write_file_set(folder, "target", lambda staging: _write_images(
        staging, folder, rig, settings, camera, grid, placement, footprint, origin, col_axis, row_axis, spacing,
        radius))


def _write_images(staging: Path, folder: Path, rig: Rig, settings, camera, grid, placement, footprint, origin,
                  col_axis, row_axis, spacing, radius) -> tuple[dict, list[str]]:
    """Write the images, ``truth.npz`` and ``geometry.toml`` into ``staging``; returns the paths they
    will have in ``folder`` and their names."""
    import tifffile

    from nlospipe.rig.camera_model import plane_wall_map
    from nlospipe.simulator.targets import render_dot_grid, render_spot, view_placements

    wall = rig.settings.wall
    cam = rig.settings.camera
    normal = np.asarray(wall.normal, float) / np.linalg.norm(wall.normal)
    files = {}
    wall_image = render_dot_grid(camera, grid, placement, noise=settings.noise, seed=settings.seed)
    tifffile.imwrite(staging / "wall.tif", wall_image)
    files["wall"] = folder / "wall.tif"
    views = []
    for k, pose in enumerate(view_placements(placement, grid, camera.centre, settings.views, settings.seed)):
        image = render_dot_grid(camera, grid, pose, noise=settings.noise, seed=settings.seed + 1 + k)
        tifffile.imwrite(staging / f"view_{k}.tif", image)
        views.append(f"view_{k}.tif")
    spot = np.asarray(settings.spot if settings.spot is not None else rig.settings.laser.spot, float)
    uv = camera.project(spot)
    spot_in_view = bool(np.all(np.isfinite(uv)) and 2 <= uv[0] <= cam.width_px - 2 and 2 <= uv[1] <= cam.height_px - 2)
    if spot_in_view:
        image = render_spot(camera, spot, wall.origin, normal, sigma_m=max(0.01, footprint), noise=settings.noise / 10,
                            seed=settings.seed + 100)
        tifffile.imwrite(staging / "spot.tif", image)
        files["spot"] = folder / "spot.tif"
    true_points, true_normals = plane_wall_map(camera, wall.origin, normal)
    np.savez(staging / "truth.npz", points=true_points, normals=true_normals, focal_px=camera.focal_px,
             principal_px=np.asarray(camera.principal_px), rotation=camera.rotation, centre=camera.centre, spot=spot)
    files["truth"] = folder / "truth.npz"

    def vec(v):
        return "[" + ", ".join(f"{x:.6f}" for x in v) + "]"

    lines = [
        "# written by nlospipe simulate target: synthetic images of a dot grid (see docs/calibration.md)",
        "[target]", f"rows = {grid.rows}", f"cols = {grid.cols}", f"spacing_m = {spacing:.6f}",
        f"radius_m = {radius:.6f}", "dark_dots = true", f"origin = {vec(origin)}",
        f"col_axis = {vec(col_axis)}", f"row_axis = {vec(row_axis)}", "",
        "[images]", 'wall = "wall.tif"', "views = [" + ", ".join(f'"{v}"' for v in views) + "]",
    ]
    if spot_in_view:
        lines.append('spot = "spot.tif"')
    else:
        lines += ["", "[measured]", f"laser_spot = {vec(spot)}   # outside the camera's view: give it measured"]
    (staging / "geometry.toml").write_text("\n".join(lines) + "\n")
    files["geometry"] = folder / "geometry.toml"
    files["spot_in_view"] = spot_in_view
    files["views"] = len(views)
    names = ["wall.tif", *views, *(["spot.tif"] if spot_in_view else []), "truth.npz", "geometry.toml"]
    return files, names
