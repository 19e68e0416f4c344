"""The PMD pixel's two taps as the measurement model sees them: gain, read noise, full scale.

A PMD pixel sorts its photo-electrons into taps A and B by the reference signal; with ``S``
electrons per frame in total and the correlated difference ``D`` the tap means are
``(S + D) / 2`` and ``(S - D) / 2``. :class:`TapModel` holds the read-out constants that turn
electrons into DN and set the noise of one frame's ``A - B`` (used by calibration to weigh its
sweep, by the simulator and the camera emulator to draw frames: :mod:`nlospipe.simulator.noise`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TapModel:
    """Read-out constants: ``gain_e_per_dn``, ``read_noise_e``, ``full_scale_dn``."""

    gain_e_per_dn: float
    read_noise_e: float
    full_scale_dn: int

    @classmethod
    def from_sensor(cls, sensor) -> "TapModel":
        full_scale = 2**sensor.adc_bits - 1
        return cls(sensor.full_well_e / full_scale, sensor.read_noise_e, full_scale)

    def frame_variance_dn2(self, total_e: np.ndarray) -> np.ndarray:
        """Variance of one frame's ``A - B`` in DN^2 (unclipped): ``(S + 2 sigma^2) / g^2 + 2/12``."""
        return (np.asarray(total_e) + 2 * self.read_noise_e**2) / self.gain_e_per_dn**2 + 2.0 / 12.0
