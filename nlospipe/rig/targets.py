r"""Planar calibration targets: a grid of dots with known spacing, and their detection in images.

Target frame
------------
A ``DotGrid`` of ``rows x cols`` dots of radius ``radius_m`` spaced ``spacing_m`` apart. Dot
``(r, c)`` sits at target coordinates ``(a, b) = (c * spacing, r * spacing)``: ``a`` runs along a
row (increasing column), ``b`` down a column (increasing row). Placed in the world, target
point ``(a, b)`` is ``origin + a col_axis + b row_axis`` (``col_axis``, ``row_axis`` orthonormal).

Detection (:func:`detect_dots`)
-------------------------------
1. darkness ``q = clip((B - I) / B, 0, 1)`` with ``B`` the median image level (dark dots on a
   bright board; bright dots use ``q = clip((I - B) / (max - B))``);
2. connected components of ``q > 0.5`` (``scipy.ndimage.label``), keeping those whose area is
   within a factor 4 of the median area;
3. sub-pixel centre = ``q``-weighted centroid over the component grown by one pixel, in
   ``(u, v)`` with pixel centres at ``(col + 0.5, row + 0.5)``;
4. grid order: the four extreme dots along the image diagonals are the target's corners
   (dot (0, 0) top left, (0, cols-1) top right, ...); a homography from those corners predicts
   every dot, each prediction takes its nearest detection, and the homography is refitted
   from all dots and the assignment repeated.

Assumptions: the camera is upright relative to the target (roll well under 45 degrees), the
target is seen from its front, and every dot is fully inside the image. The centroid of a dot's
image is not exactly the image of its centre under perspective; for dots a few pixels wide the
bias is a small fraction of a pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe.errors import NlosError


@dataclass(frozen=True)
class DotGrid:
    """A ``rows x cols`` dot grid, ``spacing_m`` between centres, dots of ``radius_m``."""

    rows: int
    cols: int
    spacing_m: float
    radius_m: float

    def __post_init__(self):
        if self.rows < 2 or self.cols < 2:
            raise ValueError("a dot grid needs at least 2 rows and 2 columns")
        if not 0 < 2 * self.radius_m < self.spacing_m:
            raise ValueError("dots must not touch: need 0 < 2 radius_m < spacing_m")

    def target_points(self) -> np.ndarray:
        """(rows * cols, 2) target coordinates ``(a, b)`` of the dot centres, row-major, metres."""
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        return np.stack([c.ravel() * self.spacing_m, r.ravel() * self.spacing_m], axis=1)


@dataclass(frozen=True)
class Placement:
    """Where a target lies in the world: ``origin`` (dot (0, 0)), in-plane unit axes ``col_axis``, ``row_axis``."""

    origin: np.ndarray
    col_axis: np.ndarray
    row_axis: np.ndarray

    @classmethod
    def make(cls, origin, col_axis, row_axis) -> "Placement":
        a = np.asarray(col_axis, float)
        b = np.asarray(row_axis, float)
        a = a / np.linalg.norm(a)
        b = b - (b @ a) * a
        if np.linalg.norm(b) < 1e-9:
            raise ValueError("row_axis must not be parallel to col_axis")
        return cls(np.asarray(origin, float), a, b / np.linalg.norm(b))

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.col_axis, self.row_axis)

    def to_world(self, ab: np.ndarray) -> np.ndarray:
        ab = np.asarray(ab, float)
        return self.origin + ab[..., :1] * self.col_axis + ab[..., 1:2] * self.row_axis

    def to_target(self, points: np.ndarray) -> np.ndarray:
        d = np.asarray(points, float) - self.origin
        return np.stack([d @ self.col_axis, d @ self.row_axis], axis=-1)


def homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """3 x 3 ``H`` with ``dst ~ H [src; 1]`` by the normalised DLT (least squares for > 4 points)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)

    def normaliser(p):
        mean = p.mean(axis=0)
        scale = np.sqrt(2) / max(np.mean(np.linalg.norm(p - mean, axis=1)), 1e-12)
        return np.array([[scale, 0, -scale * mean[0]], [0, scale, -scale * mean[1]], [0, 0, 1]])

    ts, td = normaliser(src), normaliser(dst)
    s = (np.c_[src, np.ones(len(src))] @ ts.T)
    d = (np.c_[dst, np.ones(len(dst))] @ td.T)
    rows = []
    for (x, y, _), (u, v, _) in zip(s, d):
        rows.append([-x, -y, -1, 0, 0, 0, u * x, u * y, u])
        rows.append([0, 0, 0, -x, -y, -1, v * x, v * y, v])
    _, _, vt = np.linalg.svd(np.asarray(rows))
    h = vt[-1].reshape(3, 3)
    h = np.linalg.inv(td) @ h @ ts
    return h / h[2, 2]


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.c_[np.asarray(points, float), np.ones(len(points))] @ h.T
    return p[:, :2] / p[:, 2:3]


def _blob_centres(image: np.ndarray, dark_dots: bool) -> tuple[np.ndarray, np.ndarray]:
    from scipy import ndimage

    image = np.asarray(image, float)
    if image.ndim != 2 or not np.isfinite(image).all():
        raise NlosError("a target image must be a 2-D array of finite values")
    background = float(np.median(image))
    if dark_dots:
        q = np.clip((background - image) / max(background, 1e-12), 0.0, 1.0)
    else:
        q = np.clip((image - background) / max(float(image.max()) - background, 1e-12), 0.0, 1.0)
    labels, count = ndimage.label(q > 0.5)
    if count == 0:
        return np.zeros((0, 2)), np.zeros(0)
    areas = np.bincount(labels.ravel())[1:]
    grown = ndimage.grey_dilation(labels, size=(3, 3))
    grown = np.where(labels > 0, labels, grown)
    index = np.arange(1, count + 1)
    total = ndimage.sum(q, grown, index)
    rows = np.arange(image.shape[0])[:, None] + 0.5
    cols = np.arange(image.shape[1])[None, :] + 0.5
    v = ndimage.sum(q * rows, grown, index) / total
    u = ndimage.sum(q * cols, grown, index) / total
    return np.stack([u, v], axis=1), areas.astype(float)


def detect_dots(image: np.ndarray, grid: DotGrid, dark_dots: bool = True) -> np.ndarray:
    """Image coordinates (rows * cols, 2) ``(u, v)`` of the grid's dots, row-major (module docstring)."""
    centres, areas = _blob_centres(image, dark_dots)
    if len(centres):
        keep = (areas >= np.median(areas) / 4) & (areas <= np.median(areas) * 4)
        centres = centres[keep]
    expected = grid.rows * grid.cols
    if len(centres) != expected:
        raise NlosError(f"target image: found {len(centres)} dots, expected {grid.rows} x {grid.cols} = {expected} "
                        f"(is the whole target in view, and are the dots at least ~3 pixels wide?)")
    u, v = centres[:, 0], centres[:, 1]
    corners_img = centres[[np.argmin(u + v), np.argmax(u - v), np.argmax(u + v), np.argmax(v - u)]]
    r1, c1 = grid.rows - 1, grid.cols - 1
    corners_grid = np.array([[0, 0], [c1, 0], [c1, r1], [0, r1]], float)
    nodes = np.stack(np.meshgrid(np.arange(grid.cols), np.arange(grid.rows)), axis=-1).reshape(-1, 2).astype(float)
    h = homography(corners_grid, corners_img)
    order = None
    for _ in range(3):
        predicted = apply_homography(h, nodes)
        distance = np.linalg.norm(predicted[:, None, :] - centres[None, :, :], axis=-1)
        order = distance.argmin(axis=1)
        if len(np.unique(order)) != expected:
            raise NlosError("target image: could not order the dots into the grid (strong perspective or roll?)")
        h = homography(nodes, centres[order])
    return centres[order]
