r"""Camera intrinsics and pose from images of a planar dot grid (``scipy.optimize.least_squares``).

Unknowns
--------
* intrinsics ``fpx`` and optionally the principal point ``(cx, cy)`` (model of
  :mod:`nlospipe.rig.camera_model`: pinhole, square pixels, no distortion);
* the camera pose in the world, ``(R, c)``, from the *wall view*: an image of the target lying
  flat on the wall at a known placement, which also fixes the world frame to the wall;
* for each extra *view* (the board held at another pose, to constrain the intrinsics) the
  board's pose in camera coordinates ``X_c = R_v [a, b, 0]^T + t_v``.

Least squares
-------------
Minimise the sum of squared reprojection errors (px) over every detected dot of every image,

    sum_images sum_dots || project(params; dot) - detected ||^2 ,

with rotations as rotation vectors. Initialisation: each image's homography ``H ~ K [r1 r2 t]``
(Zhang's decomposition) with the rig's nominal intrinsics. With the wall view alone, the
principal point is not separable from the pose, so it stays at its nominal value
(``estimate="focal"``); with two or more extra views ``"focal_principal"`` also fits ``(cx, cy)``.
The RMS reprojection error per image is the report of how well the model fits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from nlospipe.errors import NlosError
from nlospipe.rig.camera_model import PinholeCamera
from nlospipe.rig.targets import DotGrid, Placement, homography

ESTIMATES = ("fixed", "focal", "focal_principal")


@dataclass
class CameraCalibration:
    """Result: the calibrated ``camera`` (world pose), RMS reprojection error per image (px) and its summary."""

    camera: PinholeCamera
    rms_px: list[float]
    max_px: float
    estimate: str
    view_poses: list[tuple[np.ndarray, np.ndarray]]
    success: bool
    message: str

    @property
    def rms_all_px(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.rms_px))))


def _pose_from_homography(h: np.ndarray, focal: float, principal) -> tuple[np.ndarray, np.ndarray]:
    """``(R_v, t_v)`` of a planar target (target frame -> camera) from ``H ~ K [r1 r2 t]``."""
    k = np.array([[focal, 0, principal[0]], [0, focal, principal[1]], [0, 0, 1.0]])
    m = np.linalg.solve(k, h)
    scale = 1.0 / np.linalg.norm(m[:, 0])
    if (scale * m[:, 2])[2] < 0:
        scale = -scale
    r1, r2, t = scale * m[:, 0], scale * m[:, 1], scale * m[:, 2]
    r = np.stack([r1, r2, np.cross(r1, r2)], axis=1)
    u, _, vt = np.linalg.svd(r)
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1, 1, -1]) @ vt
    return r, t


def _project(rot_v: np.ndarray, t_v: np.ndarray, ab: np.ndarray, focal: float, cx: float, cy: float) -> np.ndarray:
    xc = np.c_[ab, np.zeros(len(ab))] @ rot_v.T + t_v
    return np.stack([cx + focal * xc[:, 0] / xc[:, 2], cy + focal * xc[:, 1] / xc[:, 2]], axis=1)


def calibrate_camera(nominal: PinholeCamera, grid: DotGrid, placement: Placement, wall_uv: np.ndarray,
                     views_uv: list[np.ndarray] = (), estimate: str | None = None) -> CameraCalibration:
    """Fit intrinsics and the camera's world pose to detected dots (module docstring).

    Parameters
    ----------
    nominal
        The rig's camera: initial intrinsics and image size.
    grid, placement
        The target and where it lies on the wall (world frame).
    wall_uv
        (rows * cols, 2) detected dots in the wall view, row-major.
    views_uv
        Detected dots of extra views of the same target at unknown poses.
    estimate
        ``"fixed"``, ``"focal"`` or ``"focal_principal"``; default ``"focal_principal"`` with two
        or more extra views, else ``"focal"``.
    """
    views_uv = list(views_uv)
    if estimate is None:
        estimate = "focal_principal" if len(views_uv) >= 2 else "focal"
    if estimate not in ESTIMATES:
        raise NlosError(f"intrinsics estimate must be one of {ESTIMATES}, got {estimate!r}")
    ab = grid.target_points()
    images = [np.asarray(wall_uv, float)] + [np.asarray(v, float) for v in views_uv]
    for uv in images:
        if uv.shape != ab.shape:
            raise NlosError(f"detected dots have shape {uv.shape}, expected {ab.shape}")
    f0, (cx0, cy0) = nominal.focal_px, nominal.principal_px
    poses0 = [_pose_from_homography(homography(ab, uv), f0, (cx0, cy0)) for uv in images]

    n_intr = {"fixed": 0, "focal": 1, "focal_principal": 3}[estimate]

    def unpack(x):
        intr = [f0, cx0, cy0]
        intr[:n_intr] = x[:n_intr]
        poses = []
        for i in range(len(images)):
            p = x[n_intr + 6 * i: n_intr + 6 * (i + 1)]
            poses.append((Rotation.from_rotvec(p[:3]).as_matrix(), p[3:]))
        return intr, poses

    def residuals(x):
        (focal, cx, cy), poses = unpack(x)
        return np.concatenate([(_project(r, t, ab, focal, cx, cy) - uv).ravel() for (r, t), uv in zip(poses, images)])

    x0 = [f0, cx0, cy0][:n_intr]
    for r, t in poses0:
        x0 += list(Rotation.from_matrix(r).as_rotvec()) + list(t)
    result = least_squares(residuals, np.asarray(x0, float), method="lm", x_scale="jac")
    (focal, cx, cy), poses = unpack(result.x)
    res = result.fun.reshape(-1, len(ab), 2)
    per_point = np.linalg.norm(res, axis=2)
    rms = [float(np.sqrt(np.mean(p**2))) for p in per_point]
    # wall view: target frame -> camera; world -> target frame is T^T (X - origin), T = [col, row, normal]
    rot_v, t_v = poses[0]
    frame = np.stack([placement.col_axis, placement.row_axis, placement.normal], axis=1)
    rotation = rot_v @ frame.T
    centre = placement.origin - rotation.T @ t_v
    camera = PinholeCamera(float(focal), (float(cx), float(cy)), rotation, centre, nominal.width_px, nominal.height_px)
    return CameraCalibration(camera, rms, float(per_point.max()), estimate, poses[1:], bool(result.success),
                             str(result.message))


def locate_spot(image: np.ndarray, camera: PinholeCamera, plane_point, plane_normal) -> tuple[np.ndarray, np.ndarray]:
    """The laser spot's image centre ``(u, v)`` and its world point on the wall plane.

    Centre = intensity-weighted centroid of the background-subtracted image over the connected
    region above half of its maximum that contains the brightest pixel.
    """
    from scipy import ndimage

    image = np.asarray(image, float)
    if image.ndim != 2 or not np.isfinite(image).all():
        raise NlosError("the spot image must be a 2-D array of finite values")
    q = image - float(np.median(image))
    peak = float(q.max())
    if peak <= 0:
        raise NlosError("the spot image has no spot brighter than its background")
    labels, _ = ndimage.label(q > 0.5 * peak)
    region = labels == labels[np.unravel_index(np.argmax(q), q.shape)]
    rows, cols = np.nonzero(region)
    w = q[rows, cols]
    uv = np.array([np.sum(w * (cols + 0.5)) / w.sum(), np.sum(w * (rows + 0.5)) / w.sum()])
    point = camera.intersect_plane(uv, plane_point, plane_normal)
    if not np.isfinite(point).all():
        raise NlosError("the laser spot's ray does not meet the wall plane in front of the camera")
    return uv, point
