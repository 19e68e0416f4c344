"""The voxel grid of the hidden volume, and the speed of light, shared by rig and transport."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

C_LIGHT_M_PER_NS = 0.299792458
"""Speed of light in vacuum, metres per nanosecond (CODATA, exact)."""


@dataclass(frozen=True)
class VoxelGrid:
    """A regular voxel grid.

    Parameters
    ----------
    origin
        Centre ``(x, y, z)`` of voxel ``(0, 0, 0)``, metres.
    voxel_size
        ``(dx, dy, dz)``, metres, all positive.
    shape
        ``(nz, ny, nx)``; voxel ``(iz, iy, ix)`` is centred at
        ``origin + (ix dx, iy dy, iz dz)``.
    """

    origin: tuple[float, float, float]
    voxel_size: tuple[float, float, float]
    shape: tuple[int, int, int]

    def __post_init__(self):
        origin = tuple(float(v) for v in self.origin)
        size = tuple(float(v) for v in self.voxel_size)
        shape = tuple(int(v) for v in self.shape)
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ValueError(f"VoxelGrid.origin must be 3 finite numbers, got {self.origin!r}")
        if len(size) != 3 or not all(math.isfinite(v) and v > 0 for v in size):
            raise ValueError(f"VoxelGrid.voxel_size must be 3 positive numbers, got {self.voxel_size!r}")
        if len(shape) != 3 or not all(v > 0 for v in shape):
            raise ValueError(f"VoxelGrid.shape must be 3 positive integers (nz, ny, nx), got {self.shape!r}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "voxel_size", size)
        object.__setattr__(self, "shape", shape)

    @property
    def size(self) -> int:
        """Number of voxels ``nz * ny * nx``."""
        nz, ny, nx = self.shape
        return nz * ny * nx

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel-centre coordinates along x, y and z, metres."""
        nz, ny, nx = self.shape
        return tuple(self.origin[i] + self.voxel_size[i] * np.arange(n) for i, n in enumerate((nx, ny, nz)))

    def to_dict(self) -> dict:
        """Plain form for store attributes: ``origin_m``, ``voxel_size_m``, ``shape_zyx``."""
        return {"origin_m": list(self.origin), "voxel_size_m": list(self.voxel_size), "shape_zyx": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict) -> "VoxelGrid":
        """Inverse of :meth:`to_dict`."""
        return cls(tuple(d["origin_m"]), tuple(d["voxel_size_m"]), tuple(int(s) for s in d["shape_zyx"]))

    def centres(self) -> np.ndarray:
        """Voxel centres, shape ``(nz, ny, nx, 3)`` as ``(x, y, z)`` metres, float64."""
        nz, ny, nx = self.shape
        ox, oy, oz = self.origin
        dx, dy, dz = self.voxel_size
        z, y, x = np.meshgrid(oz + dz * np.arange(nz), oy + dy * np.arange(ny), ox + dx * np.arange(nx),
                              indexing="ij")
        return np.stack([x, y, z], axis=-1)


def same_columns(a: VoxelGrid, b: VoxelGrid) -> bool:
    """Whether two grids have the same (y, x) columns (their depth sampling may differ)."""
    return (a.shape[1:] == b.shape[1:] and np.allclose(a.origin[:2], b.origin[:2], atol=1e-9)
            and np.allclose(a.voxel_size[:2], b.voxel_size[:2], atol=1e-12))
