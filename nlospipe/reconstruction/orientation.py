r"""Orientation pass: re-solve with every voxel a facet tilted like the surface the first solve found.

The first solve (point voxels, :mod:`nlospipe.forward.operator`) places the surface in depth.
Its depth map ``d(x, y)`` gives each detected column a slope. Over the detected columns within
:data:`WINDOW` columns whose depth lies within :data:`MAX_JUMP_M` of the column's own (so that the
slope is the surface's own and not the step to another object), the least-squares plane is

.. math::

    d(x_i, y_i) \approx d_0 + g_x (x_i - x) + g_y (y_i - y),

fitted where at least :data:`MIN_NEIGHBOURS` columns take part. ``(g_x, g_y)`` are clipped to
:data:`MAX_SLOPE` (about 56 degrees). Columns without a slope (undetected, too few neighbours)
get ``0``, a facet facing the wall. Every voxel of a column takes its column's slope, and ``P`` is
rebuilt with facets (:func:`nlospipe.forward.facets.build_facet_sparse`) on the band around the
first solve's surface only (:func:`surface_band`: the voxels from :data:`BAND_NEAR_M` in front of
to :data:`BAND_FAR_M` behind the peak of every column reaching :data:`BAND_FRACTION` of the
detection threshold; behind reaches further because the point-voxel solve places surfaces too
near the wall). The same data term (with the same noise weights) is then solved again from zero
with the same solver settings, up to ``facet_max_iter`` NNLS iterations (200 against the first
solve's 60).

A second hypothesis for the slopes (session 14): on a curved object the first solve's depth map is
flat, so the plane fit finds no slope where a sphere's rim needs steep ones. :func:`dome_slopes`
gives each connected part of the band's columns the slopes of a convex dome over its outline
(:func:`dome_hypothesis`: the parts that read flat; a part the plane fit finds tilted keeps its
plane), and :func:`nlospipe.reconstruction.problem.solve_problem` solves on those too and keeps the
dome's volume where its residual is clearly the lower (:data:`DOME_MARGIN`; the data choose; the
dome's solve stops early at
:data:`DOME_CHECKPOINTS` where it is clearly behind). On the validation renders the sphere's data
choose the dome (recall 0.75 -> 0.90) and the other three the plane fit (docs/reconstruct.md,
item 9).

Why: with point voxels the 35-degree board of the validation set came out as two terraces facing
the wall, 5.2 cm too near it, with its middle missing. The facet model knows that a tilted
surface spans depths across one column and sends its light unevenly towards the wall. Measured
on the four validation renders (one pass, ``S = 2``; docs/reconstruct.md): tilted went from
0.65 / 0.135 (recall at 10 cm / false positives) to 0.79 / 0.090, with the signed median depth
error -5.2 to -3.0 cm. Boards and letters gained recall (0.87 to 0.93, 0.94 to 0.96) and false
positives (0.075 to 0.097, 0.118 to 0.138); sphere 0.78 / 0.017 became 0.80 / 0.019. Until
session 14 a pass where no column has a slope was skipped (then it only added the facets' cosines
and samples); since the band, the footprints and the 200 iterations it runs anyway, on facets
facing the wall (our own simulated sphere on a 1 cm rig: recall 0.19 -> 0.40). The window, jump and
clip were chosen on the same renders (a 5 x 5 window with a 15 cm jump left tilted unchanged), so those
numbers are not an independent test of these constants. The band and the 200 iterations (session 7)
took the sum of recall minus false positives over the four scenes from 3.14 to 3.32 (tilted
0.94 / 0.046, boards 0.91 / 0.050; docs/reconstruct.md item 6), chosen on the same renders. One
sample per facet with its footprint in time (:mod:`nlospipe.forward.facets`, item 7) then gave
3.33, with fewer false positives on every scene (boards 0.91 / 0.046, tilted 0.89 / 0.024). The
asymmetric band (session 8, item 8) then took tilted to 0.92 / 0.024 with a signed median of
-2.3 cm (from -2.8 cm), the other scenes unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nlospipe.grid import VoxelGrid
from nlospipe.reconstruction.surface import SurfaceMaps

WINDOW = 3
"""Neighbourhood half-width, columns (a 7 x 7 window)."""

MAX_JUMP_M = 0.4
"""Neighbours whose depth differs from the column's by more than this are another surface (m)."""

MIN_NEIGHBOURS = 5
"""Columns (the column itself included) a plane fit needs."""

MAX_SLOPE = 1.5
"""Largest |dz/dx| or |dz/dy| a column may take."""

TILTED_SLOPE = 0.05
"""A column counts as tilted in the record above this |dz/dx| or |dz/dy| (about 3 degrees)."""

BAND_FRACTION = 0.25
"""A column of the first solve joins the band of the facet solve when its confidence reaches this
fraction of the detection threshold (0.05 of the reference confidence under the default relative
detection, 0.025 under the absolute one)."""

BAND_NEAR_M = 0.08
"""How far in front of (nearer the wall than) the first solve's peak the band reaches in each band column (m)."""

BAND_FAR_M = 0.25
"""How far behind (further from the wall than) the first solve's peak the band reaches (m). Larger than
:data:`BAND_NEAR_M` because the point-voxel first solve puts surfaces too near the wall (signed median
depth error of ``--orientation off`` on the validation renders: -0.2, -5.2, -3.8 and +0.1 cm on
boards, tilted, sphere, letters; docs/reconstruct.md item 8)."""

ORIENTATION_MODES = ("auto", "on", "off")

DOME_FLAT_SLOPE = 0.2
"""A part of the band (:func:`dome_hypothesis`) is domed only where the plane fit tilts its detected
columns by at most this on average (mean ``|(g_x, g_y)|``): a convex object's depth map reads flat
in the first solve, a tilted plane's shows its tilt. Measured on the four validation renders
(parts of at least :data:`MIN_NEIGHBOURS` columns): the tilted board 0.39, the sphere 0.10, the
boards 0.04 and 0.11, the letters 0.12 and 0.04."""

DOME_MARGIN = 0.9
"""The dome is kept only where its final relative residual is below this fraction of the plane
fit's: the plane fit stays the default unless the data clearly prefer the dome (the validation
sphere: 0.060 against 0.083, a ratio of 0.72; after two facet iterations on the small rig's flat
albedo and mirror boards the dome came out 1.2 % and 1.1 % lower, which a lower residual alone
would have taken)."""

DOME_CHECKPOINTS = ((20, 1.4), (60, 1.0))
"""``(iteration, factor)``: the dome's facet solve (:func:`dome_slopes`) stops early when, at that
iteration, its residual exceeds ``factor`` times the plane solve's at the same iteration. Measured
on the four validation renders (relative residual at iterations 20 / 60, plane against dome): the
sphere 0.113 / 0.086 against 0.147 / 0.078 (the dome 1.30 times behind at 20, ahead at 60,
0.060 against 0.083 at the end), boards 0.107 / 0.070 against 0.185 / 0.135, tilted
0.096 / 0.055 against 0.148 / 0.102, letters 0.162 / 0.145 against 0.301 / 0.238 (the dome over
the band's columns of every part, scratch ``/tmp/s14/dome.py``). The checkpoints only save
time: the dome is kept only where its final residual is clearly the lower (:data:`DOME_MARGIN`)."""


def surface_slopes(maps: SurfaceMaps, grid: VoxelGrid, window: int = WINDOW, max_jump_m: float = MAX_JUMP_M,
                   min_neighbours: int = MIN_NEIGHBOURS, max_slope: float = MAX_SLOPE) -> tuple[np.ndarray, np.ndarray]:
    """``(g_x, g_y)`` per column (ny, nx) of the module docstring; 0 where there is no fit."""
    depth = np.where(maps.detected, maps.peak_depth_m, np.nan)
    ny, nx = depth.shape
    dx, dy = grid.voxel_size[0], grid.voxel_size[1]
    gx, gy = np.zeros((ny, nx)), np.zeros((ny, nx))
    for iy, ix in np.argwhere(np.isfinite(depth)):
        y0, y1 = max(0, iy - window), min(ny, iy + window + 1)
        x0, x1 = max(0, ix - window), min(nx, ix + window + 1)
        patch = depth[y0:y1, x0:x1]
        near = np.isfinite(patch) & (np.abs(patch - depth[iy, ix]) <= max_jump_m)
        if near.sum() < min_neighbours:
            continue
        yy, xx = np.nonzero(near)
        design = np.stack([(xx + x0 - ix) * dx, (yy + y0 - iy) * dy, np.ones(len(xx))], axis=1)
        (sx, sy, _), *_ = np.linalg.lstsq(design, patch[near], rcond=None)
        if math.isfinite(sx) and math.isfinite(sy):
            gx[iy, ix] = float(np.clip(sx, -max_slope, max_slope))
            gy[iy, ix] = float(np.clip(sy, -max_slope, max_slope))
    return gx, gy


def dome_slopes(silhouette: np.ndarray, grid: VoxelGrid, min_columns: int = MIN_NEIGHBOURS,
                max_slope: float = MAX_SLOPE) -> tuple[np.ndarray, np.ndarray]:
    r"""``(g_x, g_y)`` per column (ny, nx): the slopes of a convex dome over each connected part
    (8-neighbours, at least ``min_columns`` columns) of ``silhouette``, 0 elsewhere.

    A convex object seen from the wall turns away from it towards its outline: a sphere of radius
    ``R`` lies ``R - sqrt(R^2 - rho^2)`` behind its nearest point at a distance ``rho`` from its
    axis, so its slope ``rho / sqrt(R^2 - rho^2)`` grows from 0 on the axis without bound at the
    outline. For an outline of any shape, ``D(x, y)`` is the distance (m) from a column's centre to
    the outline (:func:`scipy.ndimage.distance_transform_edt` on the part, less half a column),
    ``R`` its largest value plus half a column (the part's inradius) and ``rho = R - D``; the
    slope's size is as above, its direction ``-grad D / |grad D|`` (deeper away from the middle),
    and both components are clipped to ``max_slope``. On a disc this is the sphere's slopes; on a
    long part a ridge. The first solve cannot find these slopes itself: it reads the rim's light as
    the front's lateral blur, so its depth map is flat (docs/reconstruct.md, "The dome")."""
    from scipy import ndimage

    dx, dy = grid.voxel_size[0], grid.voxel_size[1]
    labels, count = ndimage.label(silhouette, structure=np.ones((3, 3), bool))
    gx, gy = np.zeros(silhouette.shape), np.zeros(silhouette.shape)
    for k in range(1, count + 1):
        part = labels == k
        if part.sum() < min_columns:
            continue
        inside = ndimage.distance_transform_edt(np.pad(part, 1), sampling=(dy, dx))[1:-1, 1:-1] - 0.5 * dx
        radius = float(inside[part].max()) + 0.5 * dx
        grad_y, grad_x = np.gradient(inside, dy, dx)
        length = np.hypot(grad_x, grad_y)
        length[length == 0] = 1.0
        rho = np.clip(radius - inside, 0.0, 0.999 * radius)
        size = rho / np.sqrt(radius**2 - rho**2)
        gx[part] = (-size * grad_x / length)[part]
        gy[part] = (-size * grad_y / length)[part]
    return np.clip(gx, -max_slope, max_slope), np.clip(gy, -max_slope, max_slope)


def dome_hypothesis(maps: SurfaceMaps, grid: VoxelGrid, plane_gx: np.ndarray, plane_gy: np.ndarray,
                    flat: float = DOME_FLAT_SLOPE) -> tuple[np.ndarray, np.ndarray, int]:
    """The slopes ``(g_x, g_y)`` of the dome hypothesis and how many parts it domes: over each
    connected part (8-neighbours, at least :data:`MIN_NEIGHBOURS` columns) of the band's columns
    (:func:`band_columns`) whose detected columns the plane fit ``(plane_gx, plane_gy)`` tilts by at
    most ``flat`` on average, :func:`dome_slopes`; the plane fit's slopes everywhere else."""
    from scipy import ndimage

    silhouette = band_columns(maps)
    labels, count = ndimage.label(silhouette, structure=np.ones((3, 3), bool))
    tilt = np.hypot(plane_gx, plane_gy)
    flat_parts = np.zeros(silhouette.shape, bool)
    domed = 0
    for k in range(1, count + 1):
        part = labels == k
        seen = part & maps.detected
        if part.sum() >= MIN_NEIGHBOURS and seen.any() and float(tilt[seen].mean()) <= flat:
            flat_parts |= part
            domed += 1
    gx, gy = dome_slopes(flat_parts, grid)
    return np.where(flat_parts, gx, plane_gx), np.where(flat_parts, gy, plane_gy), domed


def band_columns(maps: SurfaceMaps, fraction: float = BAND_FRACTION) -> np.ndarray:
    """The columns (ny, nx) that :func:`surface_band` models: confidence at least ``fraction`` times
    the threshold ``maps`` were read with."""
    return maps.confidence >= fraction * maps.threshold


def surface_band(maps: SurfaceMaps, grid: VoxelGrid, fraction: float = BAND_FRACTION, near_m: float = BAND_NEAR_M,
                 far_m: float = BAND_FAR_M) -> np.ndarray:
    """Boolean mask (grid shape) of the voxels the facet solve models: in every column whose confidence
    (its largest value, :mod:`nlospipe.reconstruction.surface`) reaches ``fraction`` times the threshold the
    first solve's ``maps`` were read with, the voxels whose centre depth ``z`` satisfies
    ``d - near_m <= z <= d + far_m`` for the column's peak depth ``d`` (metres from the wall)."""
    z = grid.axes[2]
    depth = np.where(band_columns(maps, fraction), maps.peak_depth_m, np.nan)
    offset = z[:, None, None] - depth[None].astype(np.float64)
    with np.errstate(invalid="ignore"):  # the maps are float32: a micron of slack for the rounding
        return (offset >= -near_m - 1e-6) & (offset <= far_m + 1e-6)


def voxel_slopes(gx: np.ndarray, gy: np.ndarray, grid: VoxelGrid, active: np.ndarray) -> np.ndarray:
    """(M, 2) slopes of the voxels with flat indices ``active`` (each takes its column's)."""
    _, iy, ix = np.unravel_index(np.asarray(active), grid.shape)
    return np.stack([gx[iy, ix], gy[iy, ix]], axis=1)


ORIENTATION_NEEDS = ("the orientation pass needs the sparse operator with the linear kernel, a transient whose time "
                     "model is none and no coarse-to-fine stage")


def orientation_obstacles(kernel: str, operator: str, coarse_to_fine: bool, plain_transport: bool = True) -> list[str]:
    """What keeps the orientation pass from running, in the user's terms (empty: nothing)."""
    found = [f"--operator {operator}"] if operator != "sparse" else []
    found += [f"--kernel {kernel}"] if kernel != "linear" else []
    found += ["coarse-to-fine"] if coarse_to_fine else []
    found += ["a data term other than P (a capture's C P, or a time model after P)"] if not plain_transport else []
    return found


def resolve_orientation(mode: str, solver: str, plain_transport: bool, time_resolved: bool, kernel: str,
                        operator: str, coarse_to_fine: bool = False) -> bool:
    """Whether the orientation pass runs. ``off``: no. ``on``: yes; it needs the sparse operator with
    the linear kernel, a data term that is ``P`` itself (``plain_transport``: transient input with
    time model ``none``) and no coarse-to-fine stage. ``auto``: where all of that holds, the input
    is time-resolved (:func:`nlospipe.reconstruction.noise_weights.time_resolved`, as for the noise weights)
    and the solver is NNLS."""
    if mode not in ORIENTATION_MODES:
        raise ValueError(f"orientation must be one of {', '.join(ORIENTATION_MODES)}, got {mode!r}")
    possible = kernel == "linear" and operator == "sparse" and plain_transport and not coarse_to_fine
    if mode == "on" and not possible:
        obstacles = orientation_obstacles(kernel, operator, coarse_to_fine, plain_transport)
        raise ValueError(f"{ORIENTATION_NEEDS}; here: {', '.join(obstacles)}")
    if mode == "auto":
        return possible and time_resolved and solver == "nnls"
    return mode == "on"


@dataclass(frozen=True)
class OrientationRecord:
    """What the pass did, for the volume store: columns tilted by more than :data:`TILTED_SLOPE`, their
    mean ``|g_x|`` and ``|g_y|``, the facet samples per axis, seconds (slopes and the facet P), and the
    voxels of the first solve and of the band the facet solve models (:func:`surface_band`)."""

    sloped_columns: int
    mean_abs_slope_x: float
    mean_abs_slope_y: float
    facet_samples: int
    seconds: float
    first_voxels: int = 0
    band_voxels: int = 0
    slopes: str = "plane"
    """Where the slopes came from: ``plane`` (:func:`surface_slopes`) or ``dome`` (:func:`dome_hypothesis`)."""

    def to_dict(self) -> dict:
        return {"sloped_columns": self.sloped_columns, "mean_abs_slope_x": self.mean_abs_slope_x,
                "mean_abs_slope_y": self.mean_abs_slope_y, "facet_samples": self.facet_samples,
                "seconds": self.seconds, "first_voxels": self.first_voxels, "band_voxels": self.band_voxels,
                "slopes": self.slopes}
