"""What the emulated sensor sees, for the modulation unit's current frequency, delay and shutter.

A source returns the mean electrons of the four sub-frames of one frame (tap A at reference
phases 0, 90, 180, 270 degrees), pixel by pixel. With ``S`` the electrons a pixel collects
(laser signal plus ambient) and ``D_0, D_90`` the correlated differences of the simulator
(``nlospipe.simulator.noise``), the means are ``(S + D_0)/2, (S + D_90)/2, (S - D_0)/2,
(S - D_90)/2`` -- the simulator's tap means, so sub-frame pairs reproduce its ``A - B``.

Exposure: the simulator's electrons are per frame of ``reference_exposure_us``; the emulator
scales every electron count by ``shutter / reference_exposure_us`` (the laser shutter is the
sub-frame's exposure; the camera's extra integration overhead is ignored). Laser off
(illumination sync off): ambient only, ``D = 0``. A frequency that is not one of the rig's
(e.g. the unit's 31 MHz idle) has ``D = 0``: the emulator only knows the rig's correlation.

:class:`SceneSource` -- a rendered hidden scene (``rig_sim.render_scene``). At phase word 0
it uses the rendered ``D`` exactly; at another delay it correlates the rendered binned
transient with the rig's correlation shifted by the delay (exact up to the 0.33 ns binning).

:class:`CalibrationSource` -- the directly lit calibration patch of ``simulate_calibration``:
patch pixel ``p`` sees ``D = s_p c(t_p + delay)`` with ``t_p`` its direct path time and an
attenuation that puts each tap at half of full scale at the reference exposure.

The phase word only fixes the delay modulo one period ``1/f``. A physical pulse train makes
the correlation periodic, so that would not matter; but the simulator's correlation (the
measured table, zero outside its 65.7 ns window and only roughly periodic) is not, and the
simulator's calibration samples it at the unwrapped delays ``t_k - t_direct``. To emulate the
simulator's world, the emulator unwraps the phase word's delay to the rig's sweep delay that is
congruent to it (within twice the quantisation, keeping the quantisation error); a delay that
matches none takes the copy that puts the patch centre's arrival in the first period of the
rig's time window ``[t_0 - dt/2, t_0 - dt/2 + 1/f)``. With a periodic correlation (the harmonic
model) every copy gives the same value.
"""

from __future__ import annotations

import numpy as np

from nlospipe.rig.calibration_patch import calibration_patch, sweep_delays_ns
from nlospipe.rig.config import Rig

FREQUENCY_MATCH_MHZ = 1e-3
"""A tuned frequency within this of a rig frequency counts as that frequency."""


def sensor_correlation(rig: Rig):
    """The rig's correlation model with the camera's two phases, 0 and 90 degrees."""
    from nlospipe.forward.correlation import HarmonicCorrelation, correlation_for_rig

    pmd = rig.settings.pmd
    if pmd.correlation == "harmonic":
        return HarmonicCorrelation(pmd.frequencies_mhz, (0.0, 90.0), rig.settings.sensor.demodulation_contrast,
                                   rig.settings.laser.pulse_fwhm_ns)
    return correlation_for_rig(rig)


def tap_means(total_e: np.ndarray, diff_e: np.ndarray) -> np.ndarray:
    """(4, H, W) sub-frame means from ``S`` (H, W) and ``D`` (2, H, W), as the simulator's read-out."""
    d = np.clip(diff_e, -total_e, total_e)
    a = np.maximum(0.5 * (total_e + d), 0.0)
    b = np.maximum(0.5 * (total_e - d), 0.0)
    return np.stack([a[0], a[1], b[0], b[1]])


class _Source:
    def __init__(self, rig: Rig, reference_exposure_us: float):
        self.rig = rig
        self.reference_exposure_us = float(reference_exposure_us)
        self.frequencies_mhz = rig.settings.pmd.frequencies_mhz
        cam = rig.settings.camera
        self.shape = (cam.height_px, cam.width_px)
        self._correlation = None
        self.unknown_frequencies: set[float] = set()

    @property
    def correlation(self):
        if self._correlation is None:
            self._correlation = sensor_correlation(self.rig)
        return self._correlation

    def frequency_index(self, frequency_mhz: float) -> int | None:
        index = int(np.abs(self.frequencies_mhz - frequency_mhz).argmin())
        if abs(self.frequencies_mhz[index] - frequency_mhz) <= FREQUENCY_MATCH_MHZ:
            return index
        self.unknown_frequencies.add(round(frequency_mhz, 6))
        return None

    def _difference_e(self, index: int, frequency_mhz: float, delay_ns: float) -> np.ndarray:
        """Mean tap difference (2, pixels) of the lit pixels at unit exposure, electrons."""
        raise NotImplementedError

    def means(self, frequency_mhz: float, delay_ns: float, shutter_us: float, illumination: bool) -> np.ndarray:
        """Tap means for one sub-frame: ambient always, laser light and its correlation when lit."""
        scale = shutter_us / self.reference_exposure_us
        total = self.ambient * scale
        diff = np.zeros((2,) + self.shape)
        if illumination:
            total = total + self.signal * scale
            index = self.frequency_index(frequency_mhz)
            if index is not None:
                diff[:, self._rows, self._cols] = self._difference_e(index, frequency_mhz, delay_ns) * scale
        return tap_means(total, diff)


class SceneSource(_Source):
    """A rendered hidden scene; electrons per frame of ``reference_exposure_us`` (the rig's integration time)."""

    def __init__(self, rig: Rig, rendered, reference_exposure_us: float):
        super().__init__(rig, reference_exposure_us)
        self.rendered = rendered
        self._rows, self._cols = rendered.pixel_index[:, 0], rendered.pixel_index[:, 1]
        self.signal = np.zeros(self.shape)
        self.signal[self._rows, self._cols] = rendered.signal_e
        self.ambient = np.zeros(self.shape)
        self.ambient[self._rows, self._cols] = rendered.ambient_e
        phases = list(np.round(np.asarray(rig.settings.pmd.phases_deg, float), 9))
        self._phase_count = len(phases)
        self._exact = (phases.index(0.0), phases.index(90.0)) if 0.0 in phases and 90.0 in phases else None
        self._shifted: dict = {}

    def difference(self, index: int, delay_ns: float) -> np.ndarray:
        """(2, N) mean ``D_0, D_90`` electrons per reference frame of the valid pixels."""
        if delay_ns == 0.0 and self._exact is not None and self.rendered.difference_e is not None:
            cols = [index * self._phase_count + p for p in self._exact]
            return self.rendered.difference_e[:, cols].T
        key = (index, round(delay_ns, 9))
        if key not in self._shifted:
            from nlospipe.forward.correlation import OVERSAMPLE

            pmd = self.rig.settings.pmd
            binned = self.correlation.binned(pmd.time_ns + delay_ns, pmd.time_step_ns, OVERSAMPLE)
            self._shifted[key] = binned[2 * index:2 * index + 2] @ self.rendered.transient.T.astype(np.float64)
        return self._shifted[key]

    def _difference_e(self, index: int, frequency_mhz: float, delay_ns: float) -> np.ndarray:
        return self.difference(index, delay_ns)


class CalibrationSource(_Source):
    """The directly lit calibration patch, attenuated for half-full-scale taps at ``reference_exposure_us``."""

    def __init__(self, rig: Rig, reference_exposure_us: float, ambient: bool = True):
        from nlospipe.forward.radiometry import ambient_electrons, vignetting
        from nlospipe.rig.geometry import valid_pixel_mask

        super().__init__(rig, reference_exposure_us)
        sensor = rig.settings.sensor
        self.patch = calibration_patch(rig)
        per_frame = reference_exposure_us / (sensor.integration_time_ms * 1000.0)
        self.ambient = (ambient_electrons(rig) * vignetting(rig) * per_frame if ambient else np.zeros(self.shape))
        self.ambient = np.where(valid_pixel_mask(rig), self.ambient, 0.0)
        (r0, _), (c0, _) = self.patch.rows, self.patch.cols
        rows, cols = np.nonzero(self.patch.inside)
        self._rows, self._cols = rows + r0, cols + c0
        self.signal = np.zeros(self.shape)
        self.signal[self._rows, self._cols] = np.maximum(sensor.full_well_e - self.ambient[self._rows, self._cols], 0.0)
        pmd = rig.settings.pmd
        self._window_start_ns = pmd.time_ns[0] - 0.5 * pmd.time_step_ns
        self._sweep_ns = sweep_delays_ns(rig, self.patch)

    def unwrapped_delay_ns(self, frequency_mhz: float, delay_ns: float) -> float:
        """The delay a phase word's ``delay_ns`` (in ``[0, 1/f)``) stands for (see the module docstring).

        The sweep delay of the rig that is congruent to it modulo one period, within twice the phase
        word's quantisation, keeping the quantisation error; else the copy that puts the patch centre's
        arrival in the first period of the rig's time window.
        """
        period = 1e3 / frequency_mhz
        offset = (delay_ns - self._sweep_ns + period / 2) % period - period / 2       # circular difference
        k = int(np.abs(offset).argmin())
        if abs(offset[k]) <= 2 * period / 16384 + 1e-9:
            return float(self._sweep_ns[k] + offset[k])
        centre = self.patch.direct_centre_ns + delay_ns
        return delay_ns + np.ceil((self._window_start_ns - centre) / period - 1e-12) * period

    def arrival_times_ns(self, frequency_mhz: float, delay_ns: float) -> np.ndarray:
        """Arrival times of the patch pixels for the phase word's delay ``delay_ns``."""
        return self.patch.direct_ns + self.unwrapped_delay_ns(frequency_mhz, delay_ns)

    def _difference_e(self, index: int, frequency_mhz: float, delay_ns: float) -> np.ndarray:
        c = self.correlation.sample(self.arrival_times_ns(frequency_mhz, delay_ns))[2 * index:2 * index + 2]
        return self.signal[self._rows, self._cols] * c
