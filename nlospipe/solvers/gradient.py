"""Lateral finite differences of a reconstruction volume.

The paper's spatial prior (Eq. 14, second term) penalises the ``l1`` norm of the
lateral gradient of every depth slice ``v_z`` of the volume:
``lambda * sum_z ||grad_xy v_z||_1``. :class:`GradientXY` is the operator
``[Dx; Dy]`` of Eq. (16).
"""

from __future__ import annotations

import numpy as np

from .linop import Linop


class GradientXY(Linop):
    r"""Forward differences along x and y inside each depth slice of a volume.

    For a volume ``v`` of shape ``(nz, ny, nx)`` the output ``g`` has shape
    ``(2, nz, ny, nx)`` with

    .. math::

        g_{0,z,y,x} &= v_{z,y,x+1} - v_{z,y,x}  \quad (x < n_x - 1), \qquad
        g_{0,z,y,n_x-1} = 0,

        g_{1,z,y,x} &= v_{z,y+1,x} - v_{z,y,x}  \quad (y < n_y - 1), \qquad
        g_{1,z,n_y-1,x} = 0,

    i.e. Neumann (replicate) boundaries: the difference across the last sample
    is zero. No difference is taken along z.

    The adjoint is the negative divergence with the matching boundary rule,
    for ``p = g_0`` along x (and likewise along y)

    .. math::

        (D_x^T p)_x = p_{x-1} [x \ge 1] - p_x [x \le n_x - 2],

    so ``<D v, p> = <v, D^T p>`` holds exactly. ``||D||_2^2 <= 8``.

    Parameters
    ----------
    shape_zyx
        Volume shape ``(nz, ny, nx)``.
    dtype
        Floating dtype (float32 by default).
    """

    def __init__(self, shape_zyx, dtype=np.float32):
        shape_zyx = tuple(int(s) for s in shape_zyx)
        if len(shape_zyx) != 3 or min(shape_zyx) < 1:
            raise ValueError(f"GradientXY: shape_zyx must be three positive sizes, got {shape_zyx}")
        super().__init__((2,) + shape_zyx, shape_zyx, dtype)

    def _forward(self, x):
        x = np.asarray(x, dtype=self.dtype)
        out = np.zeros(self.oshape, dtype=self.dtype)
        out[0, :, :, :-1] = x[:, :, 1:] - x[:, :, :-1]
        out[1, :, :-1, :] = x[:, 1:, :] - x[:, :-1, :]
        return out

    def _adjoint(self, y):
        y = np.asarray(y, dtype=self.dtype)
        px = y[0, :, :, :-1]
        py = y[1, :, :-1, :]
        out = np.zeros(self.ishape, dtype=self.dtype)
        out[:, :, :-1] -= px
        out[:, :, 1:] += px
        out[:, :-1, :] -= py
        out[:, 1:, :] += py
        return out
