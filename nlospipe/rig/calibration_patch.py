"""The calibration patch: the wall region the laser lights directly for the delay sweep of C.

The simulator (``nlospipe.simulator.rig_sim.simulate_calibration``) and the capture stage
(``nlospipe capture --calibration``) use the same patch: a square of ``patch_px`` pixels at
the image centre. The delay of sweep step ``k`` is ``t_k - t_direct``, with ``t_k`` the
centre of rig time bin ``k`` and ``t_direct`` the laser -> patch centre -> camera path time,
so delay ``k`` emulates light arriving in bin ``k``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe.errors import SettingsError
from nlospipe.grid import C_LIGHT_M_PER_NS
from nlospipe.rig.config import Rig
from nlospipe.rig.geometry import wall_map

PATCH_PX = 8
"""Side of the square patch, pixels (the simulator's ``CALIBRATION_PATCH_PX``)."""


@dataclass(frozen=True)
class CalibrationPatch:
    rows: tuple[int, int]        # half-open row range
    cols: tuple[int, int]        # half-open column range
    inside: np.ndarray           # (rows, cols) bool: patch pixels that see the wall
    direct_ns: np.ndarray        # (n,) laser -> wall -> camera time of each inside pixel (row-major), ns
    direct_centre_ns: float      # the same for the pixel at the patch centre, ns

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows[1] - self.rows[0], self.cols[1] - self.cols[0]


def calibration_patch(rig: Rig, patch_px: int = PATCH_PX) -> CalibrationPatch:
    s = rig.settings
    cam = s.camera
    if not 1 <= patch_px <= min(cam.height_px, cam.width_px):
        raise SettingsError(f"calibration patch of {patch_px} px does not fit the "
                            f"{cam.width_px} x {cam.height_px} image")
    wall = wall_map(rig)
    r0, c0 = (cam.height_px - patch_px) // 2, (cam.width_px - patch_px) // 2
    region = (slice(r0, r0 + patch_px), slice(c0, c0 + patch_px))
    inside = wall.valid[region]
    if not inside.any():
        raise SettingsError("the calibration patch at the image centre has no valid pixel")
    laser, camera = np.asarray(s.laser.origin, float), np.asarray(s.camera.position, float)
    points = wall.points[region][inside]
    direct = (np.linalg.norm(points - laser, axis=1) + np.linalg.norm(points - camera, axis=1)) / C_LIGHT_M_PER_NS
    centre = wall.points[r0 + patch_px // 2, c0 + patch_px // 2]
    direct_centre = float((np.linalg.norm(centre - laser) + np.linalg.norm(centre - camera)) / C_LIGHT_M_PER_NS)
    return CalibrationPatch((r0, r0 + patch_px), (c0, c0 + patch_px), inside, direct, direct_centre)


def sweep_delays_ns(rig: Rig, patch: CalibrationPatch) -> np.ndarray:
    """One source delay per rig time bin: ``time_ns - direct_centre_ns``."""
    return rig.settings.pmd.time_ns - patch.direct_centre_ns
