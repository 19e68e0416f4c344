"""Synthetic images of calibration targets seen by a pinhole camera (arrays only, no I/O).

A pixel's value is the mean over ``supersample x supersample`` sub-pixel rays of the target's
reflectance where the ray meets the target plane: ``dot_level`` inside a dot, ``board_level``
elsewhere (the board is taken as large enough to fill the view). Gaussian noise of standard
deviation ``noise`` is added from ``numpy.random.default_rng(seed)``. The spot image is a
Gaussian spot of ``sigma_m`` on the wall plane, on a dark background.

The images use exactly the camera model that :mod:`nlospipe.rig.camera_calibration` fits
(pinhole, square pixels, no distortion): a test on them checks detection and estimation, not
robustness to real lenses.
"""

from __future__ import annotations

import numpy as np

from nlospipe.rig.camera_model import PinholeCamera
from nlospipe.rig.targets import DotGrid, Placement


def _subpixel_uv(camera: PinholeCamera, supersample: int) -> np.ndarray:
    offsets = (np.arange(supersample) + 0.5) / supersample
    u = (np.arange(camera.width_px)[:, None] + offsets[None, :]).ravel()
    v = (np.arange(camera.height_px)[:, None] + offsets[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)            # (H s, W s, 2)


def _downsample(values: np.ndarray, camera: PinholeCamera, supersample: int) -> np.ndarray:
    s = supersample
    return values.reshape(camera.height_px, s, camera.width_px, s).mean(axis=(1, 3))


def render_dot_grid(camera: PinholeCamera, grid: DotGrid, placement: Placement, supersample: int = 4,
                    dot_level: float = 0.1, board_level: float = 0.9, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """Image (height, width) of the dot grid placed at ``placement`` (world frame)."""
    uv = _subpixel_uv(camera, supersample)
    points = camera.intersect_plane(uv, placement.origin, placement.normal)
    ab = placement.to_target(points)
    node = np.round(ab / grid.spacing_m)
    inside = (node[..., 0] >= 0) & (node[..., 0] < grid.cols) & (node[..., 1] >= 0) & (node[..., 1] < grid.rows)
    distance = np.linalg.norm(ab - node * grid.spacing_m, axis=-1)
    hit = np.isfinite(points).all(axis=-1)
    dot = hit & inside & (distance <= grid.radius_m)
    values = np.where(dot, dot_level, board_level)
    image = _downsample(values, camera, supersample)
    if noise > 0:
        image = image + np.random.default_rng(seed).normal(0.0, noise, image.shape)
    return image.astype(np.float32)


def render_spot(camera: PinholeCamera, spot, plane_point, plane_normal, sigma_m: float = 0.01,
                supersample: int = 4, peak: float = 1.0, background: float = 0.02, noise: float = 0.0,
                seed: int = 0) -> np.ndarray:
    """Image (height, width) of a Gaussian laser spot centred on world point ``spot`` on the wall plane."""
    uv = _subpixel_uv(camera, supersample)
    points = camera.intersect_plane(uv, plane_point, plane_normal)
    r2 = np.sum((points - np.asarray(spot, float)) ** 2, axis=-1)
    values = background + peak * np.exp(-0.5 * np.nan_to_num(r2, nan=np.inf) / sigma_m**2)
    image = _downsample(values, camera, supersample)
    if noise > 0:
        image = image + np.random.default_rng(seed).normal(0.0, noise, image.shape)
    return image.astype(np.float32)


def view_placements(placement: Placement, grid: DotGrid, towards, count: int, seed: int = 0,
                    tilt_deg: float = 25.0, lift_m: float = 0.3) -> list[Placement]:
    """``count`` board poses for intrinsics: the wall placement tilted by 50-100 % of ``tilt_deg``
    about random in-plane axes through the board centre and lifted by 50-100 % of ``lift_m``
    towards the point ``towards`` (the camera), from ``default_rng([seed, 5])``."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([seed, 5])
    centre = placement.to_world(np.array([(grid.cols - 1) / 2, (grid.rows - 1) / 2]) * grid.spacing_m)
    normal = placement.normal
    if (np.asarray(towards, float) - centre) @ normal < 0:
        normal = -normal
    out = []
    for _ in range(count):
        angle = np.radians(rng.uniform(0.5, 1.0) * tilt_deg)
        phi = rng.uniform(0, 2 * np.pi)
        axis = np.cos(phi) * placement.col_axis + np.sin(phi) * placement.row_axis
        rot = Rotation.from_rotvec(angle * axis).as_matrix()
        lifted = centre + normal * lift_m * rng.uniform(0.5, 1.0)
        origin = lifted + rot @ (placement.origin - centre)
        out.append(Placement.make(origin, rot @ placement.col_axis, rot @ placement.row_axis))
    return out
