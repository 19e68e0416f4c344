"""``import tal`` and ``export tal``: y-tal capture files <-> ``transient`` stores.

Time axes
---------
A store's ``time_ns`` holds centres of box bins of *total* path time
``(|l0 - l| + |l - x| + |x - w| + |w - c|) / c`` on one axis shared by every wall point. In a
tal file with ``t_accounts_first_and_last_bounces = False``, bin ``k`` of wall point ``w``
spans the total path ``[t_start + k dt + s_w, t_start + (k + 1) dt + s_w]`` with the point's own
shift ``s_w = |l - l0| + |w - c|`` (with the flag True, ``s_w = 0``). Import moves every point
onto the common axis (step ``dt`` or a coarser ``time_step_ns``, from the earliest to the latest
shifted edge) by mass-conserving rebinning, :func:`rebin`: the running sum of the bins,
linear between bin edges (the content spread evenly over each box), is read at the new edges
and differenced. Each arrival keeps its total and its box moves by exactly ``s_w``; at the
native step the centroid of a box is preserved exactly. Export reverses it onto a tal axis
(flag False) with ``t_start`` the earliest unshifted edge.

Rig
---
The store's rig records the file's geometry: camera position = sensor origin, looking at the
centre of the sensor points, laser origin and spot, the wall = the plane fitted to the sensor
points (refused beyond :data:`MAX_WALL_RESIDUAL_M`), the volume box and voxel size given on
the command line, ``pmd`` time bins = the common axis (frequencies and the ``harmonic``
correlation are nominal), ``laser.pulse_fwhm_ns`` = the time step (box bins) and
``camera.vignetting = false``. The camera's width and height are the grid's ``Sx`` and ``Sy``
(``S`` x 1 for a flat list) and its focal length makes the nominal pixel footprint equal the
grid spacing (what ``reconstruct``'s automatic wall binning reads). Pixel ``(row, col)`` of a
grid point is where that nominal camera sees it: ``col = ix`` and ``row = Sy - 1 - iy`` when
the grid's ``y`` points up in the view (the validation files); the store's ``wall_points`` are
the file's points, exactly.

Layers: pure array functions (:func:`rebin`, :func:`to_common_axis`, :func:`to_tal_axis`,
:func:`nlospipe.scenes.truth_file.truth_on_grid`, :func:`fit_plane`), rig construction (:func:`tal_rig`)
and the store-level :func:`import_tal` / :func:`export_tal`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from nlospipe import __version__
from nlospipe.errors import NlosError, SettingsError
from nlospipe.formats.tal import TalCapture, exported_by_nlospipe, read_tal, scene_name, write_tal
from nlospipe.grid import C_LIGHT_M_PER_NS
from nlospipe.rig.config import LaserSettings, Rig, rig_from_dict
from nlospipe.rig.geometry import camera_axes, laser_spot_normal, volume_grid
from nlospipe.scenes.truth_file import load_truth_file
from nlospipe.stores.checksum import file_sha256
from nlospipe.stores.store import check_output_path, create_store, open_store

MAX_WALL_RESIDUAL_M = 0.01
"""Largest distance of a sensor point from the fitted wall plane before import refuses (m)."""
MAX_LASER_NORMAL_DEG = 2.0
"""Largest angle between the spot's normal in the file and the fitted wall normal (the rig's model)."""
NOMINAL_FREQUENCIES_MHZ = (10.0, 120.0, 0.5)
"""The paper's sweep (start, stop, step); nominal in an imported rig, a transient does not use it."""
ROWS_PER_CHUNK_ELEMENTS = 1 << 22
"""Rebinning works on this many (point, edge) values at a time."""


# --------------------------------------------------------------------------- pure array functions


def rebin(values: np.ndarray, start: np.ndarray, step: float, out_start: float, out_step: float,
          out_bins: int) -> np.ndarray:
    """Mass-conserving rebinning of box bins onto one uniform axis.

    Row ``n`` of ``values`` (N, K) holds bins ``[start_n + k step, start_n + (k + 1) step]``.
    With ``F_n`` its running sum, linear between edges (each bin's content spread evenly) and
    constant outside, output bin ``j`` of ``[out_start + j out_step, ... + out_step]`` is
    ``F_n(e_{j+1}) - F_n(e_j)``. Rows keep their total when the output axis covers their bins.
    Returns (N, out_bins) float64.
    """
    values = np.asarray(values)
    start = np.broadcast_to(np.asarray(start, np.float64), (values.shape[0],))
    n, k = values.shape
    out = np.empty((n, out_bins), np.float64)
    ratio = out_step / step
    steps = np.arange(out_bins + 1) * ratio
    rows = max(1, ROWS_PER_CHUNK_ELEMENTS // max(k + 1, out_bins + 1))
    for r0 in range(0, n, rows):
        chunk = values[r0:r0 + rows].astype(np.float64)
        cum = np.concatenate([np.zeros((len(chunk), 1)), np.cumsum(chunk, axis=1)], axis=1)
        # positions of the output edges in input bins; (out_start - start) / step first, so an
        # aligned axis of the same step gives whole numbers exactly
        u = np.clip((out_start - start[r0:r0 + rows])[:, None] / step + steps[None, :], 0.0, k)
        index = np.minimum(np.floor(u).astype(np.int64), k - 1)
        frac = u - index
        edge_sum = (np.take_along_axis(cum, index, axis=1)
                    + frac * np.take_along_axis(chunk, index, axis=1))
        out[r0:r0 + rows] = np.diff(edge_sum, axis=1)
    return out


def common_axis(first_edges_m: np.ndarray, bins: int, step_m: float, out_step_m: float) -> tuple[float, int]:
    """Start (m) and bin count of the axis of step ``out_step_m`` from the earliest first edge to the
    latest last edge of rows of ``bins`` bins of ``step_m`` starting at ``first_edges_m``."""
    lo = float(np.min(first_edges_m))
    hi = float(np.max(first_edges_m)) + bins * step_m
    return lo, max(1, int(math.ceil((hi - lo) / out_step_m - 1e-9)))


def to_common_axis(capture: TalCapture, step_m: float | None = None) -> tuple[np.ndarray, float, float]:
    """A capture's bins on one total-path axis: ``(transient (S, n), first edge (m), step (m))``.

    ``step_m`` (default ``delta_t``) must not be finer than ``delta_t``.
    """
    step_m = capture.delta_t_m if step_m is None else float(step_m)
    first = capture.t_start_m + capture.fixed_legs_m()
    start, count = common_axis(first, capture.bins, capture.delta_t_m, step_m)
    transient = rebin(capture.H.T, first, capture.delta_t_m, start, step_m, count)
    return transient, start, step_m


def to_tal_axis(transient: np.ndarray, first_edge_m: float, step_m: float,
                fixed_legs_m: np.ndarray) -> tuple[np.ndarray, float]:
    """The inverse of :func:`to_common_axis` for the flag False: bins of total path starting at
    ``first_edge_m`` (one axis) moved onto tal's axis, each point by ``-fixed_legs_m``.
    Returns ``(H (T, S), t_start_m)``; ``delta_t = step_m``."""
    first = first_edge_m - np.asarray(fixed_legs_m, np.float64)
    start, count = common_axis(first, transient.shape[1], step_m, step_m)
    return rebin(transient, first, step_m, start, step_m, count).T, start


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares plane through ``points`` (N, 3): ``(centroid, unit normal, largest |distance|)``."""
    points = np.asarray(points, np.float64)
    centroid = points.mean(axis=0)
    if len(points) < 3:
        raise NlosError("a wall plane needs at least 3 sensor points")
    _, s, vt = np.linalg.svd(points - centroid, full_matrices=False)
    if s[1] <= 1e-9 * max(s[0], 1e-300):
        raise NlosError("the sensor points lie on one line: they do not define a wall plane")
    normal = vt[2]
    return centroid, normal, float(np.max(np.abs((points - centroid) @ normal)))


# --------------------------------------------------------------------------- the rig of a capture


def _in_plane(vector: np.ndarray, normal: np.ndarray) -> np.ndarray | None:
    vector = vector - (vector @ normal) * normal
    norm = np.linalg.norm(vector)
    return None if norm < 1e-12 else vector / norm


def _grid_axes(capture: TalCapture, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit in-plane directions in which a grid's x index and y index grow (any pair for a list)."""
    points = capture.sensor_points
    if capture.grid_shape is not None:
        sx, sy = capture.grid_shape
        grid = points.reshape(sx, sy, 3)
        ex = _in_plane(np.diff(grid, axis=0).mean(axis=(0, 1)), normal) if sx > 1 else None
        ey = _in_plane(np.diff(grid, axis=1).mean(axis=(0, 1)), normal) if sy > 1 else None
    else:
        centred = points - points.mean(axis=0)
        _, _, vt = np.linalg.svd(centred - np.outer(centred @ normal, normal), full_matrices=False)
        ex, ey = _in_plane(vt[0], normal), _in_plane(vt[1], normal)
    if ex is None and ey is None:
        raise NlosError("the sensor grid's points do not spread over the wall")
    if ex is None:
        ex = np.cross(ey, normal)
    if ey is None:
        ey = np.cross(normal, ex)
    return ex, ey


def grid_spacing_m(capture: TalCapture) -> float:
    """Median distance between neighbours along the grid's x index (nearest neighbours for a list)."""
    points = capture.sensor_points
    if capture.grid_shape is not None:
        sx, sy = capture.grid_shape
        if sx < 2:
            raise NlosError(f"the sensor grid is {sx} x {sy} points: nlospipe needs at least 2 along x "
                            f"(the first index of H)")
        step = np.linalg.norm(np.diff(points.reshape(sx, sy, 3), axis=0), axis=-1)
        return float(np.median(step))
    if len(points) < 2:
        raise NlosError("a capture with one sensor point cannot be reconstructed")
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(points).query(points, k=2)
    return float(np.median(distance[:, 1]))


def _footprint_focal_px(settings, target_m: float) -> float:
    """The focal length (px) whose nominal pixel footprint is ``target_m`` (at most), by bisection."""
    from nlospipe.forward.wall_patches import pixel_footprint_m

    def footprint(focal: float) -> float:
        camera = dataclasses.replace(settings.camera, fov_deg=None, focal_px=focal)
        try:
            return pixel_footprint_m(Rig(dataclasses.replace(settings, camera=camera)))
        except SettingsError:  # so wide that part of the view misses the wall
            return math.inf

    lo, hi = 1e-3, 1e9  # footprint(lo) > target >= footprint(hi)
    if footprint(hi) > target_m:
        raise NlosError("cannot place a nominal camera: its view of the wall stays coarser than the grid spacing")
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        if footprint(mid) > target_m:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1 + 1e-12:
            break
    return hi


def tal_rig(capture: TalCapture, *, volume: tuple[float, ...], voxel_size_m: float, first_edge_m: float,
            step_m: float, bins: int, name: str, description: str = "") -> tuple[Rig, np.ndarray, dict]:
    """The rig a capture was taken with, and the (row, col) of each sensor point (S, 2) int32.

    Returns ``(rig, pixel_index, facts)`` with ``facts`` the numbers the rig rests on (wall fit
    residual, nominal footprint) for the store's metadata. See the module docstring.
    """
    centroid, normal, residual = fit_plane(capture.sensor_points)
    if residual > MAX_WALL_RESIDUAL_M:
        raise NlosError(f"the sensor points are not on one plane: one lies {100 * residual:.1f} cm from the "
                        f"fitted wall (at most {100 * MAX_WALL_RESIDUAL_M:.0f} cm); nlospipe models a planar wall")
    camera_position = capture.sensor_origin
    if (camera_position - centroid) @ normal < 0:
        normal = -normal
    if (camera_position - centroid) @ normal <= 1e-6:
        raise NlosError("the sensor origin lies in the plane of the wall; it must look at the wall from in front")
    facing = capture.sensor_normals @ normal
    if np.any(facing <= 0):
        raise NlosError(f"{int((facing <= 0).sum())} sensor normal(s) point away from the sensor origin "
                        f"(into the wall)")
    spot_normal = capture.laser_normal * (1.0 if capture.laser_normal @ normal >= 0 else -1.0)
    angle = math.degrees(math.acos(min(1.0, float(spot_normal @ normal))))
    if angle > MAX_LASER_NORMAL_DEG:
        raise NlosError(f"the laser spot's normal is {angle:.1f} deg from the wall's (at most "
                        f"{MAX_LASER_NORMAL_DEG:g} deg): nlospipe models the spot on the wall plane")
    ex, ey = _grid_axes(capture, normal)
    if capture.grid_shape is not None:
        width, height = capture.grid_shape
    else:
        width, height = capture.points, 1
    if width > 4096 or height > 4096:
        raise NlosError(f"the sensor grid ({width} x {height}) exceeds nlospipe's 4096 pixels per side")
    lo, hi = (tuple(float(v) for v in volume[:3]), tuple(float(v) for v in volume[3:]))
    plain = {
        "name": name, "description": description,
        "wall": {"origin": centroid.tolist(), "normal": normal.tolist()},
        "camera": {"position": camera_position.tolist(), "look_at": centroid.tolist(), "up": ey.tolist(),
                   "width_px": int(width), "height_px": int(height), "fov_deg": 45.0, "vignetting": False},
        "laser": {"origin": capture.laser_origin.tolist(), "spot": capture.laser_spot.tolist(),
                  "pulse_fwhm_ns": step_m / C_LIGHT_M_PER_NS},
        "volume": {"min_corner": list(lo), "max_corner": list(hi), "voxel_size_m": float(voxel_size_m)},
        "pmd": {"frequency_start_mhz": NOMINAL_FREQUENCIES_MHZ[0], "frequency_stop_mhz": NOMINAL_FREQUENCIES_MHZ[1],
                "frequency_step_mhz": NOMINAL_FREQUENCIES_MHZ[2], "phases_deg": [0.0, 90.0],
                "time_start_ns": (first_edge_m + step_m / 2) / C_LIGHT_M_PER_NS,
                "time_step_ns": step_m / C_LIGHT_M_PER_NS, "time_bins": int(bins), "correlation": "harmonic"},
    }
    settings = rig_from_dict(plain).settings
    spacing = grid_spacing_m(capture)
    # the spacing to a micrometre (float32 points carry ~0.1 um of noise), a hair below it so that
    # reconstruct's floor(voxel / footprint) counts whole grid steps (2 for 2.5 cm points, 5 cm voxels)
    target = (round(spacing, 6) or spacing) * (1 - 1e-9)
    focal = _footprint_focal_px(settings, target)
    fov = math.degrees(2 * math.atan(0.5 * width / focal))
    camera = {"fov_deg": fov} if 0.1 <= fov <= 170.0 else {"fov_deg": None, "focal_px": focal}
    plain["camera"] |= camera
    rig = rig_from_dict(plain)
    right, down, _ = camera_axes(rig)
    if capture.grid_shape is not None:
        sx, sy = capture.grid_shape
        ix, iy = np.divmod(np.arange(sx * sy), sy)
        col = ix if right @ ex >= 0 else sx - 1 - ix
        row = iy if down @ ey >= 0 else sy - 1 - iy
    else:
        col, row = np.arange(capture.points), np.zeros(capture.points, np.int64)
    from nlospipe.forward.wall_patches import pixel_footprint_m

    facts = {"wall_fit_max_residual_m": residual, "grid_spacing_m": spacing,
             "nominal_pixel_footprint_m": pixel_footprint_m(rig), "laser_normal_angle_deg": angle}
    return rig, np.stack([row, col], axis=1).astype(np.int32), facts


# --------------------------------------------------------------------------- store level


@dataclass(frozen=True)
class ImportSummary:
    """What :func:`import_tal` wrote (for the CLI's message)."""

    path: Path
    points: int
    bins: int
    time_start_ns: float
    time_stop_ns: float
    time_step_ns: float
    grid_shape: tuple[int, int] | None
    volume_shape_zyx: tuple[int, int, int]
    voxel_size_m: float
    scene: str
    truth: bool


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_tal` wrote."""

    path: Path
    points: int
    bins: int
    h_format: str
    t_start_m: float
    delta_t_m: float


def _check_volume(volume, voxel_size_m: float) -> tuple[float, ...]:
    volume = tuple(float(v) for v in volume)
    if len(volume) != 6 or not all(math.isfinite(v) for v in volume):
        raise SettingsError("--volume needs 6 finite numbers MINX,MINY,MINZ,MAXX,MAXY,MAXZ (metres)")
    if any(hi <= lo for lo, hi in zip(volume[:3], volume[3:])):
        raise SettingsError(f"--volume: the maximum must exceed the minimum on every axis, got {volume}")
    if volume[5] <= 0:
        raise SettingsError(f"--volume: the box lies behind the wall (its largest z is {volume[5]:g} m; the hidden "
                            f"volume is at z > 0, in front of the wall)")
    if not (math.isfinite(voxel_size_m) and voxel_size_m > 0):
        raise SettingsError(f"--voxel-size must be > 0 (metres), got {voxel_size_m}")
    return volume


def import_tal(path: str | Path, output: str | Path, volume, voxel_size_m: float, truth: str | Path | None = None,
               time_step_ns: float | None = None, overwrite: bool = False) -> ImportSummary:
    """Convert a y-tal capture into a ``transient`` store (module docstring: time axis, rig, pixels).

    Parameters
    ----------
    volume
        The hidden-volume box ``(minx, miny, minz, maxx, maxy, maxz)``, metres.
    voxel_size_m
        Voxel edge of the rig's volume grid, metres.
    truth
        Optional ``.npz`` (``x_m``, ``y_m``, ``depth_m`` [y, x], ``albedo`` [y, x]): ground truth
        written as ``truth/depth_m``, ``truth/albedo``, ``truth/coverage`` and ``truth/occupancy``
        on the volume grid (:func:`nlospipe.scenes.truth_file.truth_on_grid`).
    time_step_ns
        Bin width of the store's axis, ns; default the file's ``delta_t / c``; not finer.
    """
    path = Path(path)
    output = check_output_path(output, overwrite, [path], "transient")
    volume = _check_volume(volume, voxel_size_m)
    capture = read_tal(path)
    native_ns = capture.delta_t_m / C_LIGHT_M_PER_NS
    if time_step_ns is None:
        step_m = capture.delta_t_m
    else:
        coarsest = next(f for f in fields(LaserSettings) if f.name == "pulse_fwhm_ns").metadata["hi"]
        if not (math.isfinite(time_step_ns) and time_step_ns > 0):
            raise SettingsError(f"--time-step-ns must be a positive number of ns, got {time_step_ns:g}")
        if time_step_ns < native_ns * (1 - 1e-9):
            raise SettingsError(f"--time-step-ns {time_step_ns:g} is finer than the file's bins "
                                f"({native_ns:.6g} ns = delta_t {capture.delta_t_m:g} m / c); give >= {native_ns:.6g}")
        if time_step_ns > coarsest:  # the bin width is the imported rig's time resolution (its pulse width)
            raise SettingsError(f"--time-step-ns {time_step_ns:g} is coarser than the {coarsest:g} ns time resolution "
                                f"a rig may have; give at most {coarsest:g}")
        step_m = time_step_ns * C_LIGHT_M_PER_NS
    transient, first_edge, step_m = to_common_axis(capture, step_m)
    if first_edge < 0:
        raise NlosError(f"tal file {str(path)!r}: its bins start at a total path of {first_edge:.4f} m, before the "
                        f"laser fires (t_start {capture.t_start_m:g} m, t_accounts_first_and_last_bounces "
                        f"{capture.accounts_first_last}); nlospipe's time axis starts at 0")
    scene = scene_name(capture.scene_info) or path.stem
    rig, pixel_index, facts = tal_rig(
        capture, volume=volume, voxel_size_m=voxel_size_m, first_edge_m=first_edge, step_m=step_m,
        bins=transient.shape[1], name=f"tal-{scene}",
        description=f"imported from the y-tal capture {path.resolve()}")
    grid = volume_grid(rig)
    truth_maps = load_truth_file(truth, rig, grid) if truth is not None else None
    order = np.lexsort((pixel_index[:, 1], pixel_index[:, 0]))  # row-major pixel order, as every store
    step_ns = step_m / C_LIGHT_M_PER_NS
    metadata = {
        "method": "exact", "source": "tal", "calibrated_units": False, "source_file": str(path.resolve()),
        "source_checksum": file_sha256(path),
        "scene_info": capture.scene_info, "h_format": "T_Sx_Sy" if capture.grid_shape else "T_Si",
        "grid_shape_sx_sy": list(capture.grid_shape) if capture.grid_shape else None,
        "native_delta_t_m": capture.delta_t_m, "t_start_m": capture.t_start_m,
        "t_accounts_first_and_last_bounces": capture.accounts_first_last, "time_resolution_ns": step_ns,
        "laser_normal": capture.laser_normal.tolist(), "grid": grid.to_dict(),
        "truth_checksum": file_sha256(Path(truth)) if truth is not None else None,
    } | facts
    settings = {"scene": scene, "volume_m": list(volume), "voxel_size_m": float(voxel_size_m),
                "time_step_ns": step_ns, "truth": str(Path(truth).resolve()) if truth is not None else None}
    with create_store(output, "transient", rig=rig.to_dict(), settings=settings, metadata=metadata,
                      overwrite=overwrite) as out:
        out.put("transient", transient[order].astype(np.float32))
        out.put("time_ns", rig.settings.pmd.time_ns)
        out.put("wall_points", capture.sensor_points[order])
        out.put("wall_normals", capture.sensor_normals[order])
        out.put("pixel_index", pixel_index[order])
        if truth_maps is not None:
            for key in ("depth_m", "albedo", "coverage", "occupancy"):
                out.put(f"truth/{key}", truth_maps[key])
    time_ns = rig.settings.pmd.time_ns
    return ImportSummary(output, capture.points, len(time_ns), float(time_ns[0] - step_ns / 2),
                         float(time_ns[-1] + step_ns / 2), step_ns, capture.grid_shape, grid.shape,
                         grid.voxel_size[0], scene, truth_maps is not None)


def _tal_order(pixel_index: np.ndarray, as_list: bool = False) -> tuple[tuple[int, int] | None, np.ndarray]:
    """Grid shape ``(Sx, Sy)`` and each sample's flat tal index when the pixels fill a rectangle at
    least 2 x 2 (``ix = col - min col``, ``iy = max row - row``: tal's y grows upwards in the
    image), else (or with ``as_list``) ``(None, store order)``."""
    rows, cols = pixel_index[:, 0].astype(np.int64), pixel_index[:, 1].astype(np.int64)
    sy, sx = int(rows.max() - rows.min() + 1), int(cols.max() - cols.min() + 1)
    ix, iy = cols - cols.min(), rows.max() - rows
    flat = ix * sy + iy
    if not as_list and min(sx, sy) >= 2 and sx * sy == len(pixel_index) and len(np.unique(flat)) == len(flat):
        return (sx, sy), flat
    return None, np.arange(len(pixel_index))


def export_tal(store_path: str | Path, output: str | Path, overwrite: bool = False) -> ExportSummary:
    """Write a ``transient`` store as a y-tal capture (``t_accounts_first_and_last_bounces`` False).

    ``T_Sx_Sy`` when the samples fill a rectangle of the camera image at least 2 x 2
    (:func:`_tal_order`), else ``T_Si`` in store order. Each sample is rebinned from the store's total-path axis
    onto tal's axis, shifted by its own ``|l - l0| + |w - c|``; ``delta_t`` is the store's step times c.
    Volume stores are refused: y-tal defines no file for reconstructions.
    """
    store = open_store(store_path)
    label = f"store {str(store.path)!r}"
    if store.kind == "volume":
        raise NlosError(f"{label} is a volume store: y-tal has no file format for reconstructions, so export tal "
                        "writes transient stores only "
                        "(nlospipe render writes a volume as TIFF, PNG, PLY, OME-Zarr and ImageJ TIFF)")
    if store.kind != "transient":
        hint = "; pre-factor it first (nlospipe prefactor)" if store.kind == "capture" else ""
        raise NlosError(f"{label} is a {store.kind!r} store; export tal writes transient stores{hint}")
    if not store.rig:
        raise NlosError(f"{label} records no rig (the laser and camera positions are needed)")
    output = Path(output)
    if output.exists() and not overwrite:
        from nlospipe.errors import OutputExistsError

        raise OutputExistsError(f"output {str(output)!r} already exists; pass --overwrite to replace it")
    source = store.metadata.get("source_file")
    if source and output.exists() and output.resolve() == Path(source).resolve():
        raise NlosError(f"output {str(output)!r} is the file {str(store.path)!r} was imported from; writing it would "
                        f"replace the original render with a rebinned copy. Choose another -o")
    if output.is_file() and not exported_by_nlospipe(output):
        raise NlosError(f"output {str(output)!r} is not a file that nlospipe export wrote (its scene_info has no "
                        f"'exported_by: nlospipe' line); --overwrite replaces only those. Remove it yourself or "
                        f"choose another -o")
    rig = rig_from_dict(store.rig)
    s = rig.settings
    time_ns = store.array("time_ns").astype(np.float64)
    if len(time_ns) < 2:
        raise NlosError(f"{label} has {len(time_ns)} time bin(s); tal needs an even axis of at least 2")
    step_ns = float(np.median(np.diff(time_ns)))
    if not np.allclose(np.diff(time_ns), step_ns, rtol=1e-6, atol=1e-9):
        raise NlosError(f"{label}: its time bins are not evenly spaced")
    points = store.array("wall_points").astype(np.float64)
    normals = store.array("wall_normals").astype(np.float64)
    transient = store.array("transient")
    camera, spot, origin = (np.asarray(v, np.float64) for v in (s.camera.position, s.laser.spot, s.laser.origin))
    legs = np.linalg.norm(spot - origin) + np.linalg.norm(points - camera, axis=1)
    step_m = float(f"{step_ns * C_LIGHT_M_PER_NS:.12g}")  # 0.01, not 0.009999999999999905, after ns and back
    H, t_start = to_tal_axis(transient, (time_ns[0] - step_ns / 2) * C_LIGHT_M_PER_NS, step_m, legs)
    # a store imported from a flat list goes back as one (its one-row pixel layout is no grid)
    grid_shape, flat = _tal_order(store.array("pixel_index"), store.metadata.get("h_format") == "T_Si")
    order = np.argsort(flat, kind="stable")
    info = {"scene": store.settings.get("scene"), "exported_by": f"nlospipe {__version__}",
            "store_id": store.id, "store_path": str(store.path.resolve()),
            "source_file": store.metadata.get("source_file")}
    # YAML, as y-tal reads scene_info: one "key: value" line each, values as JSON strings (valid YAML)
    scene_info = "".join(f"{key}: {json.dumps(str(value))}\n" for key, value in info.items() if value)
    capture = TalCapture(
        H=H[:, order].astype(np.float32), grid_shape=grid_shape, sensor_points=points[order],
        sensor_normals=normals[order] / np.linalg.norm(normals[order], axis=1, keepdims=True),
        sensor_origin=camera, laser_origin=origin, laser_spot=spot, laser_normal=laser_spot_normal(rig),
        t_start_m=t_start, delta_t_m=step_m, accounts_first_last=False,
        scene_info=scene_info)
    write_tal(output, capture, overwrite=overwrite)
    return ExportSummary(output, capture.points, capture.bins, "T_Sx_Sy" if grid_shape else "T_Si",
                         t_start, step_m)
