"""Store-level capture: drive the modulation unit and the ToF camera, write the store in place.

Three layers (``docs/capture.md`` has the whole story):

* pure array functions -- :func:`phase_groups`, :func:`average_frames` (frame averaging with
  outlier-frame rejection), :func:`merge_exposures` (HDR), :func:`plan_capture`;
* :func:`run_capture`, the acquisition loop that writes a ``capture`` or, with
  ``settings.calibration``, a ``calibration_capture`` store through
  :mod:`nlospipe.stores.inplace`: each frequency is committed as soon as it is complete;
* the CLI wrapper ``nlospipe capture`` (:mod:`nlospipe.cli.capture`).

Scene capture, per modulation frequency ``f`` (the rig's ``pmd`` frequencies, in order):
for each shutter of the HDR list, for each *phase step* (a camera frame gives the 0 and 90
degree difference images at once; a rig phase ``phi`` beyond that is reached by delaying the
source by ``-phi / (360 f)`` with the phase word), ``frames`` frames are read and averaged
with outlier rejection; optional dark frames (illumination sync off) follow. Shutters are
merged per pixel (the longest unsaturated one, scaled to the longest shutter), dark
difference images subtracted, invalid pixels zeroed, and the frequency is written and
committed. Calibration capture: the camera reads only the calibration patch (region of
interest); per frequency the source delay is swept over ``time_ns - t_direct`` (one delay per
rig time bin, as ``simulate calibration``); dark frames give ``ambient_intensity``.

The loop never imports the solver stack; ``--device sim`` imports the simulator to build the
emulated bench (:mod:`nlospipe.devices.emulators`).
"""

from __future__ import annotations

import math
import shlex
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nlospipe import strict
from nlospipe.devices.camera import FRAME_PERIOD_MAX_US, Roi, difference_images
from nlospipe.devices.errors import DeviceError, DeviceLimitError
from nlospipe.devices.modulation import (
    check_frequency,
    check_shutter,
    duty_cycle,
    frame_period_for_duty,
    phase_word,
    phase_word_delay_ns,
)
from nlospipe.errors import OutputExistsError, SettingsError, StoreError, Terminated
from nlospipe.progress import QUIET
from nlospipe.rig.calibration_patch import calibration_patch, sweep_delays_ns
from nlospipe.rig.compare import DATA_SECTIONS, rig_differences
from nlospipe.rig.config import Rig
from nlospipe.rig.geometry import volume_grid, wall_map
from nlospipe.scenes.catalog import SCENES
from nlospipe.stores.inplace import Planned, create_in_place, reopen_in_place, take_lock
from nlospipe.stores.schema import ArraySpec
from nlospipe.stores.store import check_output_path, jsonable, now_utc, open_store, swap_into_place

SERIAL_OVERHEAD_S = 0.01
"""Estimated time per burst for the serial commands and the USB control requests (hardware estimate)."""


def _spec(axes, dtype, units, doc) -> ArraySpec:
    return ArraySpec(tuple(axes), dtype, units, doc)


CAPTURE_ARRAYS: dict[str, ArraySpec] = {
    "acquisition/started_unix_s": _spec(("frequency",), "float64", "s",
                                        "wall-clock time the frequency's first burst started (Unix time)"),
    "acquisition/seconds": _spec(("frequency",), "float64", "s", "wall-clock time the frequency took"),
    "acquisition/temperature_c": _spec(("frequency",), "float32", "deg C",
                                       "mean sensor temperature in the frames' headers; NaN: not reported"),
    "acquisition/frequency_true_mhz": _spec(("frequency",), "float64", "MHz",
                                            "frequency the synthesiser's tuning word realises"),
    "acquisition/retries": _spec(("frequency",), "int32", "",
                                 "device retries (serial re-sends, camera re-reads / reconnects) during the frequency"),
    "acquisition/frames_used": _spec(("frequency", "shutter"), "int32", "",
                                     "frames averaged per phase step after outlier rejection (minimum over steps)"),
    "acquisition/frames_rejected": _spec(("frequency", "shutter"), "int32", "",
                                         "outlier frames rejected, summed over phase steps"),
    "acquisition/phase_word": _spec(("frequency", "phase"), "int32", "",
                                    "14-bit phase word of the phase step that measured each phase"),
    "dark/measurements": _spec(("y", "x", "frequency", "phase"), "float32", "DN",
                               "mean A - B of the dark frames (illumination off) at the longest shutter; "
                               "already subtracted from measurements"),
    "dark/intensity": _spec(("y", "x", "frequency", "phase"), "float32", "DN",
                            "mean A + B of the dark frames at the longest shutter (ambient level)"),
    "hdr/shutter_index": _spec(("y", "x", "frequency", "phase"), "uint8", "",
                               "index into metadata.shutters_us of the exposure each measurement comes from"),
}
"""Arrays of a ``capture`` store written by ``nlospipe capture`` beyond the required ones."""

CALIBRATION_ARRAYS: dict[str, ArraySpec] = {
    name: CAPTURE_ARRAYS[name] for name in ("acquisition/started_unix_s", "acquisition/seconds",
                                            "acquisition/temperature_c", "acquisition/frequency_true_mhz",
                                            "acquisition/retries")
} | {
    "acquisition/frames_used": _spec(("delay", "frequency"), "int32", "",
                                     "frames averaged per delay after outlier rejection (minimum over phase steps)"),
    "acquisition/frames_rejected": _spec(("delay", "frequency"), "int32", "", "outlier frames rejected per delay"),
    "acquisition/delay_realised_ns": _spec(("delay", "frequency"), "float64", "ns",
                                           "delay the 14-bit phase word realises (the requested delay plus its "
                                           "quantisation error)"),
    "ambient_intensity": _spec(("frequency", "phase"), "float32", "DN",
                               "laser-off tap sum A + B averaged over the patch (ambient level)"),
    "dark/measurements": _spec(("frequency", "phase"), "float32", "DN",
                               "laser-off A - B averaged over the patch; already subtracted from measurements"),
}
"""Arrays of a ``calibration_capture`` store written by ``nlospipe capture --calibration`` beyond the required ones."""

DATA_ARRAYS = ("measurements", "variance", "saturated", "valid", "intensity", "saturated_fraction", "ambient_intensity",
               "dark/measurements", "dark/intensity", "hdr/shutter_index", "acquisition/frequency_true_mhz",
               "acquisition/frames_used", "acquisition/frames_rejected", "acquisition/phase_word",
               "acquisition/delay_realised_ns")
"""The arrays that depend only on the scene, the settings and the noise (a resumed capture equals an
uninterrupted one in these); the other ``acquisition/`` arrays record times, temperatures and retries."""


# -- settings and plan ---------------------------------------------------------------------------
DEVICES = ("sim", "usb")


@dataclass(frozen=True)
class CaptureSettings:
    """Settings of ``nlospipe capture`` (recorded in the store; a resume must repeat them).

    frames          frames averaged per measurement
    calibration     record the calibration delay sweep instead of a scene capture
    shutters_us     laser shutter per sub-frame, us; several: HDR (empty: the rig's integration time,
                    capped at the unit's maximum)
    dark_frames     laser-off frames per frequency (None: 0 for a scene capture, ``frames`` for calibration)
    duty_cycle      laser duty cycle the frame period is paced for (None: 99 % of the unit's limit)
    outlier_sigma   a frame whose mean differs from the median frame by more than this many standard
                    errors is rejected (0: keep every frame)
    device          "sim" or "usb"
    scene, seed, ambient, samples_per_voxel   what the emulated camera sees (``--device sim``)
    """

    frames: int = strict.field_spec(lo=1, doc="frames averaged per measurement")
    calibration: bool = strict.field_spec(False, doc="record the calibration delay sweep")
    shutters_us: tuple[int, ...] = strict.field_spec((), unit="us", doc="laser shutter per sub-frame (several: HDR)")
    dark_frames: int | None = strict.field_spec(None, lo=0, doc="laser-off frames per frequency")
    duty_cycle: float | None = strict.field_spec(None, lo=0.0, lo_open=True, hi=1.0, hi_open=True,
                                                 hint="a fraction: 0.03 is 3 %", doc="laser duty cycle to pace for")
    outlier_sigma: float = strict.field_spec(6.0, lo=0.0, doc="standard errors from the median frame to reject at")
    device: str = strict.field_spec("sim", choices=DEVICES, doc="the devices or their emulators")
    scene: str | None = strict.field_spec(None, doc="sim: hidden scene (one of SCENES); usb: a label")
    seed: int | None = strict.field_spec(None, doc="sim: noise seed")
    ambient: bool | None = strict.field_spec(None, doc="sim: ambient room light on or off")
    samples_per_voxel: int | None = strict.field_spec(None, lo=1, doc="sim: surface samples per voxel edge")

    def __post_init__(self):
        strict.check_fields(self)
        if self.device == "sim" and self.scene is not None and self.scene not in SCENES:
            raise SettingsError(f"scene: {self.scene!r} is not one of {', '.join(map(repr, SCENES))} "
                                f"(the emulated camera's scenes)")
        if self.calibration and len(self.shutters_us) > 1:
            raise SettingsError("an HDR shutter list is for scene captures; a calibration uses one shutter")
        if len(set(self.shutters_us)) != len(self.shutters_us):
            raise SettingsError("the shutter list repeats a value")

    @property
    def dark(self) -> int:
        if self.dark_frames is not None:
            return self.dark_frames
        return self.frames if self.calibration else 0


@dataclass(frozen=True)
class PhaseGroup:
    """One phase step: the source delayed by ``-offset_deg`` of a period; ``members`` are
    (rig phase index, difference image: 0 for offset, 1 for offset + 90 deg)."""

    offset_deg: float
    members: tuple[tuple[int, int], ...]

    def word(self) -> int:
        """Phase word of the step: ``round(-offset / 360 * 16384) & 0x3FFF`` (frequency independent)."""
        return math.floor(-self.offset_deg / 360.0 * 16384 + 0.5) & 0x3FFF


def phase_groups(phases_deg) -> list[PhaseGroup]:
    """Cover the rig's phases with camera frames: each frame gives ``phi`` and ``phi + 90`` degrees."""
    def apart(a: float, b: float, by: float) -> bool:
        return abs((b - a - by + 180.0) % 360.0 - 180.0) < 1e-9

    remaining = [(i, float(p) % 360.0) for i, p in enumerate(phases_deg)]
    groups = []
    while remaining:
        i, p = remaining.pop(0)
        group = PhaseGroup(p, ((i, 0),))
        for k, (j, q) in enumerate(remaining):
            if apart(p, q, 90.0):            # q = p + 90: the step's second image
                group = PhaseGroup(p, ((i, 0), (j, 1)))
            elif apart(p, q, -90.0):         # q = p - 90: a step at q whose second image is p
                group = PhaseGroup(q, ((j, 0), (i, 1)))
            else:
                continue
            remaining.pop(k)
            break
        groups.append(group)
    return groups


@dataclass(frozen=True)
class CapturePlan:
    """What the loop will do (derived from the rig, the settings and the device limits)."""

    frequencies_mhz: np.ndarray
    phases_deg: np.ndarray
    groups: tuple[PhaseGroup, ...]
    shutters_us: tuple[int, ...]
    frame_periods_us: tuple[int, ...]
    frames: int
    dark_frames: int
    duty_cycle: float  # what the frame periods give (the largest over the shutters), at most the one asked for
    delays_ns: np.ndarray | None = None
    roi: Roi | None = None
    patch: object = None

    @property
    def bursts_per_frequency(self) -> int:
        steps = len(self.delays_ns) if self.delays_ns is not None else 1
        return steps * len(self.groups) * len(self.shutters_us) + (len(self.shutters_us) if self.dark_frames else 0)

    @property
    def measurement_steps(self) -> int:
        """Progress steps per frequency (one per lit burst)."""
        steps = len(self.delays_ns) if self.delays_ns is not None else 1
        return steps * len(self.groups) * len(self.shutters_us)

    def hardware_seconds(self, frequencies: int | None = None) -> float:
        """Estimated time on hardware: frames at their paced frame period plus per-burst overhead."""
        count = len(self.frequencies_mhz) if frequencies is None else frequencies
        steps = len(self.delays_ns) if self.delays_ns is not None else 1
        per_frequency = 0.0
        for period in self.frame_periods_us:
            per_frequency += steps * len(self.groups) * (self.frames * period * 1e-6 + SERIAL_OVERHEAD_S)
            if self.dark_frames:
                per_frequency += self.dark_frames * period * 1e-6 + SERIAL_OVERHEAD_S
        return count * per_frequency


def default_shutter_us(rig: Rig, modulation_profile) -> int:
    """The rig's integration time as a shutter, capped at the unit's limits."""
    wanted = int(round(rig.settings.sensor.integration_time_ms * 1000.0))
    return int(min(max(wanted, modulation_profile.shutter_min_us), modulation_profile.shutter_max_us))


def plan_capture(rig: Rig, settings: CaptureSettings, modulation_profile, subframes: int = 4,
                 frame_period_min_us: int = 1) -> CapturePlan:
    """Check every setting against the device limits (before anything is sent) and lay out the sweep."""
    pmd = rig.settings.pmd
    frequencies = pmd.frequencies_mhz
    for f in frequencies:
        check_frequency(modulation_profile, float(f))
    shutters = tuple(int(s) for s in settings.shutters_us) or (default_shutter_us(rig, modulation_profile),)
    for s in shutters:
        check_shutter(modulation_profile, s)
    duty = settings.duty_cycle if settings.duty_cycle is not None else 0.99 * modulation_profile.duty_cycle_max
    if not duty < modulation_profile.duty_cycle_max:
        limit = 100 * modulation_profile.duty_cycle_max
        raise DeviceLimitError(f"duty cycle {100 * duty:g} % is not below the {limit:g} % limit of "
                               f"{modulation_profile.name}")
    periods = tuple(max(frame_period_min_us, frame_period_for_duty(s, subframes, duty)) for s in shutters)
    if max(periods) > FRAME_PERIOD_MAX_US:
        raise DeviceLimitError(f"a duty cycle of {duty:g} ({100 * duty:g} %) paces frames {max(periods) / 6e7:.4g} "
                               f"minutes apart, longer than the camera can be told "
                               f"({FRAME_PERIOD_MAX_US / 6e7:.3g} min); --duty-cycle is a fraction: 0.03 is 3 %")
    duty = max(duty_cycle(s, p, subframes) for s, p in zip(shutters, periods))  # what the periods give
    groups = tuple(phase_groups(pmd.phases_deg))
    delays = roi = patch = None
    if settings.calibration:
        patch = calibration_patch(rig)
        delays = sweep_delays_ns(rig, patch)
        roi = Roi(patch.rows[0], patch.cols[0], *patch.shape)
    return CapturePlan(frequencies, np.asarray(pmd.phases_deg, float), groups, shutters, periods, settings.frames,
                       settings.dark, duty, delays, roi, patch)


# -- frame processing (pure) ---------------------------------------------------------------------
@dataclass
class FrameAverage:
    """The average of one burst, per difference image (0 and 90 deg of the step) and pixel."""

    mean: np.ndarray         # (2, rows, cols) mean A - B, DN
    tap_sum: np.ndarray      # (2, rows, cols) mean A + B, DN
    variance: np.ndarray     # (2, rows, cols) sample variance of one frame's A - B, DN^2 (NaN for 1 frame)
    saturated: np.ndarray    # (2, rows, cols) a tap at full scale in some kept frame
    used: int
    rejected: int


def frame_statistics(difference: np.ndarray, tap_sum: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(n, 4): per frame, the mean over ``mask`` of A + B (both steps) and of A - B (both steps)."""
    return np.concatenate([tap_sum[:, :, mask].mean(axis=2), difference[:, :, mask].mean(axis=2)], axis=1)


def outlier_frames(stats: np.ndarray, noise_se: np.ndarray, sigma: float) -> np.ndarray:
    """Bool (n,): frames to reject.

    A frame is an outlier when one of its statistics differs from the median over frames by
    more than ``sigma`` times a robust scale: ``max(1.4826 MAD, noise_se)``, where
    ``noise_se`` is the standard error the shot and read noise alone give the statistic
    (so identical frames, or very few, never make a tiny scale). Needs 3 frames or more;
    if more than half would go, none is rejected (the burst is not a few glitches).
    """
    n = len(stats)
    if sigma <= 0 or n < 3:
        return np.zeros(n, bool)
    median = np.median(stats, axis=0)
    mad = np.median(np.abs(stats - median), axis=0)
    scale = np.maximum(1.4826 * mad, noise_se)
    reject = (np.abs(stats - median) > sigma * scale).any(axis=1)
    if reject.sum() > (n - 1) // 2:
        return np.zeros(n, bool)
    return reject


def average_frames(subframes: np.ndarray, mask: np.ndarray, full_scale: int, gain_e_per_dn: float,
                   read_noise_e: float, outlier_sigma: float) -> FrameAverage:
    """Average a burst of raw frames ``(n, 4, rows, cols)`` after rejecting outlier frames.

    ``mask`` (rows, cols) selects the pixels the outlier statistics use (valid pixels). The
    noise scale of :func:`outlier_frames` comes from the tap model: one frame's ``A - B`` has
    variance ``(S + 2 sigma_read^2) / g^2 + 1/6`` DN^2 for ``S = g (A + B)`` electrons.
    """
    difference, tap_sum, saturated = difference_images(subframes, full_scale)
    n = len(difference)
    keep = np.ones(n, bool)
    if mask.any() and outlier_sigma > 0 and n >= 3:
        stats = frame_statistics(difference, tap_sum, mask)
        electrons = np.maximum(tap_sum[:, :, mask].mean(axis=0) * gain_e_per_dn, 0.0)      # (2, m)
        frame_var = (electrons + 2 * read_noise_e**2) / gain_e_per_dn**2 + 1.0 / 6.0
        se = np.sqrt(frame_var.mean(axis=1) / mask.sum())                                   # (2,)
        keep = ~outlier_frames(stats, np.concatenate([se, se]), outlier_sigma)
    used = int(keep.sum())
    d = difference[keep].astype(np.float64)
    mean = d.mean(axis=0)
    variance = (np.maximum((d**2).sum(axis=0) - used * mean**2, 0.0) / (used - 1) if used > 1
                else np.full(mean.shape, np.nan))
    return FrameAverage(mean, tap_sum[keep].mean(axis=0, dtype=np.float64), variance, saturated[keep].any(axis=0),
                        used, n - used)


def merge_exposures(means: np.ndarray, variances: np.ndarray, saturated: np.ndarray,
                    shutters_us) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """HDR merge of ``(S, ...)`` measurements taken at ``S`` shutters.

    Per element, the longest shutter whose measurement is not saturated is used (the shortest if
    all are), scaled by ``s_ref / s`` to the longest shutter ``s_ref`` (variance by its square).
    Returns mean, variance, saturated (True only where every shutter saturated), shutter index.
    """
    shutters = np.asarray(shutters_us, float)
    reference = shutters.max()
    order = np.argsort(-shutters, kind="stable")
    index = np.full(means.shape[1:], -1, np.int64)
    for k in order:
        index = np.where((index < 0) & ~saturated[k], k, index)
    index = np.where(index < 0, int(np.argmin(shutters)), index)
    pick = np.take_along_axis
    scale = (reference / shutters)[index]
    mean = pick(means, index[None], 0)[0] * scale
    variance = pick(variances, index[None], 0)[0] * scale**2
    return mean, variance, saturated.all(axis=0), index


# -- devices -------------------------------------------------------------------------------------
@dataclass
class Devices:
    """The two drivers of one capture (and the emulated bench behind them for ``--device sim``)."""

    unit: object
    camera: object
    kind: str
    bench: object = None
    profile_sources: dict = field(default_factory=dict)

    def open(self) -> None:
        self.camera.open()
        try:
            self.unit.open()
        except BaseException:
            self.camera.close()
            raise

    def close(self) -> None:
        try:
            self.unit.close()
        finally:
            try:
                self.camera.close()
            finally:
                if self.bench is not None:
                    self.bench.close()

    @property
    def retries(self) -> int:
        return self.unit.retries_used + self.camera.retries_used

    def identity(self) -> dict:
        from nlospipe.devices.profiles import profile_dict

        out = {"kind": self.kind, "modulation": self.unit.identity(), "camera": self.camera.identity(),
               "profiles": {"modulation": profile_dict(self.unit.profile), "camera": profile_dict(self.camera.profile)},
               "profile_files": dict(self.profile_sources)}
        return out


# -- the loop ------------------------------------------------------------------------------------
class CaptureInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM: ``terminated``) during a capture; ``message`` says what the partial store keeps."""

    def __init__(self, message: str, terminated: bool = False):
        super().__init__(message)
        self.message = message
        self.terminated = terminated


@dataclass
class CaptureResult:
    path: Path
    complete: bool
    frequencies_done: int
    frequencies_total: int
    written_now: int
    retries: int
    seconds: float
    hardware_estimate_s: float
    note: str = ""


def _settings_record(settings: CaptureSettings) -> dict:
    record = asdict(settings)
    record["shutters_us"] = list(settings.shutters_us)
    record["dark_frames"] = settings.dark
    return jsonable(record)


def _compare_settings(old: dict, new: dict, label: str) -> None:
    for key in sorted(set(old) | set(new)):
        if old.get(key) != new.get(key):
            raise SettingsError(f"--resume: {label} was captured with {key} = {old.get(key)!r}, this command asks for "
                                f"{new.get(key)!r}; repeat the original options (or start over with --overwrite)")


def output_state(path: str | Path) -> str:
    """'absent', 'partial' or 'complete' (raises StoreError for something that is not a store)."""
    path = Path(path)
    if not path.exists():
        return "absent"
    store = open_store(path, allow_partial=True)
    return "complete" if store.record.get("complete") else "partial"


def _layout(rig: Rig, plan: CapturePlan, calibration: bool, truth: dict | None):
    cam = rig.settings.camera
    H, W = cam.height_px, cam.width_px
    F, P, S = len(plan.frequencies_mhz), len(plan.phases_deg), len(plan.shutters_us)
    valid = wall_map(rig).valid
    static = {"frequencies_mhz": plan.frequencies_mhz, "phases_deg": plan.phases_deg}
    common = {"acquisition/started_unix_s": Planned((F,), 0), "acquisition/seconds": Planned((F,), 0),
              "acquisition/temperature_c": Planned((F,), 0), "acquisition/frequency_true_mhz": Planned((F,), 0),
              "acquisition/retries": Planned((F,), 0)}
    if calibration:
        D = len(plan.delays_ns)
        static["delays_ns"] = plan.delays_ns
        planned = {"measurements": Planned((D, F, P), 1), "intensity": Planned((D, F, P), 1),
                   "saturated_fraction": Planned((D, F, P), 1), "acquisition/frames_used": Planned((D, F), 1),
                   "acquisition/frames_rejected": Planned((D, F), 1),
                   "acquisition/delay_realised_ns": Planned((D, F), 1)} | common
        if plan.dark_frames:
            planned |= {"ambient_intensity": Planned((F, P), 0), "dark/measurements": Planned((F, P), 0)}
        return planned, static, CALIBRATION_ARRAYS
    static["valid"] = valid
    planned = {"measurements": Planned((H, W, F, P), 2), "variance": Planned((H, W, F, P), 2),
               "saturated": Planned((H, W, F, P), 2), "acquisition/frames_used": Planned((F, S), 0),
               "acquisition/frames_rejected": Planned((F, S), 0), "acquisition/phase_word": Planned((F, P), 0)} | common
    if plan.dark_frames:
        planned |= {"dark/measurements": Planned((H, W, F, P), 2), "dark/intensity": Planned((H, W, F, P), 2)}
    if S > 1:
        planned["hdr/shutter_index"] = Planned((H, W, F, P), 2)
    if truth is not None:
        static |= truth
    return planned, static, CAPTURE_ARRAYS


def _truth_arrays(rendered) -> dict:
    if rendered is None:
        return None
    out = {f"truth/{name}": rendered.truth[name] for name in ("depth_m", "albedo", "coverage", "occupancy")}
    out["truth/transient"] = rendered.transient
    return out


class _Loop:
    """One session of the acquisition loop (scene or calibration)."""

    def __init__(self, rig: Rig, settings: CaptureSettings, plan: CapturePlan, devices: Devices, writer, advance):
        self.rig, self.settings, self.plan, self.devices, self.writer, self.advance = (
            rig, settings, plan, devices, writer, advance)
        sensor = rig.settings.sensor
        self.gain = sensor.conversion_gain_e_per_dn
        self.read_noise = sensor.read_noise_e
        info = devices.camera.info
        self.full_scale = info.full_scale
        self.subframes = info.subframes
        self.overhead = devices.camera.profile.integration_overhead_us
        self.valid = wall_map(rig).valid

    def _burst(self, f_true: float, word: int, shutter: int, period: int, frames: int, lit: bool, roi: Roi | None):
        unit, camera = self.devices.unit, self.devices.camera
        unit.set_phase_word(word)
        unit.set_shutter(shutter, frame_period_us=period, subframes=self.subframes)
        camera.configure(integration_us=shutter + self.overhead, frame_period_us=period, roi=roi, illumination=lit)
        return camera.acquire(frames)

    def _average(self, batch, mask):
        return average_frames(batch.subframes, mask, self.full_scale, self.gain, self.read_noise,
                              self.settings.outlier_sigma)

    def run_frequency(self, fi: int) -> None:
        plan, writer = self.plan, self.writer
        started = time.time()
        retries_before = self.devices.retries
        f_true = self.devices.unit.set_frequency(float(plan.frequencies_mhz[fi]))
        temperatures = []
        if plan.delays_ns is None:
            self._scene_frequency(fi, f_true, temperatures)
        else:
            self._calibration_frequency(fi, f_true, temperatures)
        self.devices.unit.idle()
        t = np.asarray(temperatures, float)
        writer.write("acquisition/started_unix_s", fi, started)
        writer.write("acquisition/seconds", fi, time.time() - started)
        writer.write("acquisition/temperature_c", fi, np.nanmean(t) if np.isfinite(t).any() else np.nan)
        writer.write("acquisition/frequency_true_mhz", fi, f_true)
        writer.write("acquisition/retries", fi, self.devices.retries - retries_before)
        writer.commit(fi)

    def _scene_frequency(self, fi: int, f_true: float, temperatures: list) -> None:
        plan, writer = self.plan, self.writer
        n_shutter, n_phase = len(plan.shutters_us), len(plan.phases_deg)
        H, W = self.valid.shape
        means = np.zeros((n_shutter, n_phase, H, W))
        variances = np.zeros_like(means)
        tap_sums = np.zeros_like(means)
        saturated = np.zeros(means.shape, bool)
        dark_d = np.zeros((n_shutter, 2, H, W))
        dark_sum = np.zeros((n_shutter, 2, H, W))
        words = np.zeros(n_phase, np.int32)
        used = np.zeros(n_shutter, np.int32)
        rejected = np.zeros(n_shutter, np.int32)
        for si, (shutter, period) in enumerate(zip(plan.shutters_us, plan.frame_periods_us)):
            counts = []
            for group in plan.groups:
                batch = self._burst(f_true, group.word(), shutter, period, plan.frames, True, None)
                temperatures.extend(batch.temperature_c)
                avg = self._average(batch, self.valid)
                counts.append(avg.used)
                rejected[si] += avg.rejected
                for phase, pair in group.members:
                    means[si, phase], variances[si, phase] = avg.mean[pair], avg.variance[pair]
                    tap_sums[si, phase] = avg.tap_sum[pair]
                    saturated[si, phase] = avg.saturated[pair]
                    words[phase] = group.word()
                self.advance(1, status=f"{plan.frequencies_mhz[fi]:g} MHz")
            used[si] = min(counts)
            if plan.dark_frames:
                batch = self._burst(f_true, 0, shutter, period, plan.dark_frames, False, None)
                dark = self._average(batch, self.valid)
                dark_d[si], dark_sum[si] = dark.mean, dark.tap_sum
        pair_of = np.zeros(n_phase, np.int64)
        for group in plan.groups:
            for phase, pair in group.members:
                pair_of[phase] = pair
        if plan.dark_frames:
            means -= dark_d[:, pair_of]
        if plan.frames == 1:  # no sample variance: the tap model's, from the measured tap sum
            electrons = np.maximum(tap_sums, 0.0) * self.gain
            variances = (electrons + 2 * self.read_noise**2) / self.gain**2 + 1.0 / 6.0
        mean, variance, sat, index = merge_exposures(means, variances, saturated, plan.shutters_us)
        invalid = ~self.valid
        for array in (mean, variance, index):
            array[:, invalid] = 0
        sat[:, invalid] = False

        def move(a):  # (P, H, W) -> (H, W, P)
            return np.moveaxis(a, 0, -1)

        writer.write("measurements", (slice(None), slice(None), fi), move(mean))
        writer.write("variance", (slice(None), slice(None), fi), move(variance))
        writer.write("saturated", (slice(None), slice(None), fi), move(sat))
        writer.write("acquisition/frames_used", fi, used)
        writer.write("acquisition/frames_rejected", fi, rejected)
        writer.write("acquisition/phase_word", fi, words)
        if n_shutter > 1:
            writer.write("hdr/shutter_index", (slice(None), slice(None), fi), move(index))
        if plan.dark_frames:
            ref = int(np.argmax(plan.shutters_us))
            dark_phase = np.where(invalid, 0.0, dark_d[ref][pair_of])
            dark_int = np.where(invalid, 0.0, dark_sum[ref][pair_of])
            writer.write("dark/measurements", (slice(None), slice(None), fi), move(dark_phase))
            writer.write("dark/intensity", (slice(None), slice(None), fi), move(dark_int))

    def _calibration_frequency(self, fi: int, f_true: float, temperatures: list) -> None:
        plan, writer = self.plan, self.writer
        shutter, period = plan.shutters_us[0], plan.frame_periods_us[0]
        r0, c0 = plan.roi.row0, plan.roi.col0
        mask = plan.patch.inside & self.valid[r0:r0 + plan.roi.rows, c0:c0 + plan.roi.cols]
        n_delay, n_phase = len(plan.delays_ns), len(plan.phases_deg)
        meas = np.zeros((n_delay, n_phase))
        intensity = np.zeros_like(meas)
        sat_fraction = np.zeros_like(meas)
        used = np.zeros(n_delay, np.int32)
        rejected = np.zeros(n_delay, np.int32)
        realised = np.zeros(n_delay)
        period_ns = 1e3 / f_true
        for k, delay in enumerate(plan.delays_ns):
            counts = []
            for group in plan.groups:
                word = phase_word(f_true, delay - group.offset_deg / 360.0 * period_ns)
                batch = self._burst(f_true, word, shutter, period, plan.frames, True, plan.roi)
                temperatures.extend(batch.temperature_c)
                avg = self._average(batch, mask)
                counts.append(avg.used)
                rejected[k] += avg.rejected
                for phase, pair in group.members:
                    meas[k, phase] = avg.mean[pair][mask].mean()
                    intensity[k, phase] = avg.tap_sum[pair][mask].mean()
                    sat_fraction[k, phase] = avg.saturated[pair][mask].mean()
                if group is plan.groups[0]:
                    got = phase_word_delay_ns(word, f_true)
                    realised[k] = delay + ((got - delay + period_ns / 2) % period_ns - period_ns / 2)
                self.advance(1, status=f"{plan.frequencies_mhz[fi]:g} MHz")
            used[k] = min(counts)
        if plan.dark_frames:
            batch = self._burst(f_true, 0, shutter, period, plan.dark_frames, False, plan.roi)
            dark = self._average(batch, mask)
            pair_of = np.zeros(n_phase, np.int64)
            for group in plan.groups:
                for phase, pair in group.members:
                    pair_of[phase] = pair
            dark_d = np.array([dark.mean[p][mask].mean() for p in pair_of])
            dark_i = np.array([dark.tap_sum[p][mask].mean() for p in pair_of])
            meas -= dark_d[None, :]
            writer.write("ambient_intensity", fi, dark_i)
            writer.write("dark/measurements", fi, dark_d)
        writer.write("measurements", (slice(None), fi), meas)
        writer.write("intensity", (slice(None), fi), intensity)
        writer.write("saturated_fraction", (slice(None), fi), sat_fraction)
        writer.write("acquisition/frames_used", (slice(None), fi), used)
        writer.write("acquisition/frames_rejected", (slice(None), fi), rejected)
        writer.write("acquisition/delay_realised_ns", (slice(None), fi), realised)


STAGING_SUFFIX = ".new"
"""``capture --overwrite`` of an existing store writes the new one at ``<out>.new`` and swaps it in at the end."""


def staging_path(output: str | Path) -> Path:
    """Where a capture that replaces the store at ``output`` is written until it is complete."""
    output = Path(output)
    return output.with_name(output.name + STAGING_SUFFIX)


def write_target(output: str | Path, *, resume: bool = False, overwrite: bool = False) -> Path:
    """The folder this run writes: ``output``, or :func:`staging_path` beside it when ``overwrite``
    replaces an existing store (which stays whole until the new capture is complete) or when
    ``resume`` continues such an interrupted replacement."""
    output = Path(output)
    staging = staging_path(output)
    staged = output_state(staging)
    if staged == "complete":
        raise OutputExistsError(
            f"{str(staging)!r} holds a complete capture that replaced {str(output)!r} only in part (the swap was "
            f"interrupted); keep it with: rm -rf {shlex.quote(str(output))} && mv {shlex.quote(str(staging))} "
            f"{shlex.quote(str(output))}, or delete it; then run again")
    if resume and staged == "partial":
        if output_state(output) == "partial":
            raise OutputExistsError(f"both {str(output)!r} and {str(staging)!r} are partial captures; --resume "
                                    f"cannot tell which to continue: delete the one you do not want")
        return staging
    if overwrite and output_state(output) != "absent":
        return staging
    return output


def preflight(rig: Rig, settings: CaptureSettings, output: str | Path, *, resume: bool = False,
              overwrite: bool = False) -> str:
    """Check ``output`` before any device is built or touched; returns 'absent', 'partial' or
    'complete': the state of the store this run continues (with ``resume``) or replaces.

    An existing output needs ``resume`` or ``overwrite``; a store to resume must be of the right
    kind and have been captured with the same settings and rig (the error names the first
    difference). With ``resume``, an interrupted ``--overwrite`` (a partial :func:`staging_path`)
    is the store continued.
    """
    output = Path(output)
    kind = "calibration_capture" if settings.calibration else "capture"
    target = write_target(output, resume=resume, overwrite=overwrite)
    state = "partial" if (resume and target != output) else output_state(output)
    if state != "absent" and not resume:
        check_output_path(output, True, kind=kind)  # a store of another kind, or a foreign folder, is refused
    if state != "absent" and not (resume or overwrite):
        hint = "continue it with --resume or replace it with --overwrite" if state == "partial" else \
            "pass --overwrite to replace it"
        raise OutputExistsError(f"output {str(output)!r} already exists ({state}); {hint}")
    if resume and state != "absent":
        resumed = target if target != output else output
        previous = open_store(resumed, kind, allow_partial=True)
        label = f"the {'partial ' if state == 'partial' else ''}store {str(resumed)!r}"
        _compare_settings(previous.settings, _settings_record(settings), label)
        changed = rig_differences(previous.rig, jsonable(rig.to_dict()), DATA_SECTIONS)
        if changed:
            raise SettingsError(f"--resume: {label} was captured with a different rig ({'; '.join(changed[:3])}); "
                                f"pass the rig file it was captured with, or the store itself as --rig")
    return state


def run_capture(rig: Rig, settings: CaptureSettings, output: str | Path, devices: Devices, *, resume: bool = False,
                overwrite: bool = False, progress=QUIET, rendered=None) -> CaptureResult:
    """Capture into ``output`` (a ``capture`` or ``calibration_capture`` store written in place).

    ``devices`` are opened here and always closed. With ``resume`` a partial store at ``output``
    is continued (its settings and rig must match, :func:`preflight`); with neither ``resume``
    nor ``overwrite`` an existing output is an error. With ``overwrite`` an existing store stays
    until the new capture is complete: the new one is written at :func:`staging_path` and swapped
    in at the end, so an interrupted re-capture loses nothing (``resume`` continues it).
    ``rendered`` (``--device sim``) supplies the ground truth.
    """
    output = Path(output)
    kind = "calibration_capture" if settings.calibration else "capture"
    try:
        target = write_target(output, resume=resume, overwrite=overwrite)
        state = preflight(rig, settings, output, resume=resume, overwrite=overwrite)
        if resume and state == "complete":
            total = len(open_store(output, kind).array("frequencies_mhz"))
            return CaptureResult(output, True, total, total, 0, 0, 0.0, 0.0, note="already complete; nothing to resume")
        plan_capture(rig, settings, devices.unit.profile)  # every limit checked before a device is touched
        devices.open()
    except BaseException:
        devices.close()
        raise
    resuming = resume and state == "partial"
    t0 = time.perf_counter()
    writer = None
    guard = None
    outcome = "complete"
    try:
        info = devices.camera.info
        cam = rig.settings.camera
        if (info.width, info.height) != (cam.width_px, cam.height_px):
            raise DeviceError(f"the camera's sensor is {info.width} x {info.height} px, the rig's camera "
                              f"{cam.width_px} x {cam.height_px} px: use the rig file of this camera")
        plan = plan_capture(rig, settings, devices.unit.profile, info.subframes, info.frame_period_min_us)
        if target != output:  # the store being replaced is held too: no other writer may be in it
            guard = take_lock(output)
        if resuming:
            writer = reopen_in_place(target, kind, CALIBRATION_ARRAYS if settings.calibration else CAPTURE_ARRAYS)
        else:
            planned, static, specs = _layout(rig, plan, settings.calibration, _truth_arrays(rendered))
            writer = create_in_place(target, kind, rig=rig.to_dict(), settings=_settings_record(settings),
                                     metadata=_metadata(rig, settings, plan, devices), planned=planned, static=static,
                                     progress_axis="frequency", progress_length=len(plan.frequencies_mhz),
                                     overwrite=overwrite, extra_specs=specs)
        done = writer.done()
        todo = [int(i) for i in np.flatnonzero(~done)]
        sessions = list(writer.record["metadata"].get("sessions") or [])
        sessions.append({"started": now_utc(), "resumed": resuming, "frequencies_to_do": len(todo),
                         "devices": devices.identity(), "hardware_estimate_s": plan.hardware_seconds(len(todo))})
        writer.update_metadata(sessions=sessions)
        progress.note(_plan_note(plan, len(todo), devices.kind))
        wanted_us = rig.settings.sensor.integration_time_ms * 1000.0
        if not settings.shutters_us and max(plan.shutters_us) < wanted_us:
            progress.note(f"note: the rig's integration time ({wanted_us / 1000:g} ms) exceeds the shutter limit of "
                          f"{devices.unit.profile.name} ({devices.unit.profile.shutter_max_us} us); capturing at "
                          f"{max(plan.shutters_us)} us, {max(plan.shutters_us) / wanted_us:.3g} of the rig's exposure")
        written = 0
        retries0 = devices.retries
        with progress.task("capturing" if not settings.calibration else "calibration sweep",
                           total=len(todo) * plan.measurement_steps) as advance:
            loop = _Loop(rig, settings, plan, devices, writer, advance)
            for fi in todo:
                loop.run_frequency(fi)
                written += 1
        sessions[-1] |= {"ended": now_utc(), "outcome": "complete", "frequencies_written": written,
                         "retries": devices.retries - retries0}
        bench = devices.bench.report() if devices.bench is not None else None
        writer.update_metadata(sessions=sessions, **({"emulator": bench} if bench else {}))
        store = writer.finalize()
        path = store.path
        if target != output:  # the replaced store goes only now, with the new one complete
            swap_into_place(target, output)
            path = output
        if not settings.calibration:  # a sweep's saturated rows are calibrate's to reject
            final = open_store(path, kind, verify=False)
            note = saturation_note(final.array("saturated"), final.array("valid"))
            if note:
                progress.note(note)
        return CaptureResult(path, True, len(done), len(done), written, devices.retries - retries0,
                             time.perf_counter() - t0, plan.hardware_seconds(written))
    except KeyboardInterrupt as exc:
        outcome = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted (Ctrl-C)"
        raise CaptureInterrupted(_partial_message(writer, target, output), terminated=isinstance(exc, Terminated)) \
            from None
    except DeviceError as exc:
        outcome = f"device fault: {exc}"
        if writer is None:
            raise
        raise DeviceError(f"{exc}\nstopped: {_partial_message(writer, target, output)}") from exc
    except OSError as exc:  # disk full, or the output's folder became read-only: what is done stays
        outcome = f"write failed: {exc.strerror or exc}"
        if writer is None:
            raise StoreError(f"cannot write {str(target)!r}: {exc.strerror or exc}") from exc
        raise StoreError(f"writing {str(target)!r} failed: {exc.strerror or exc}; stopped: "
                         f"{_partial_message(writer, target, output)}") from exc
    finally:
        try:
            if writer is not None and outcome != "complete":
                _end_session(writer, outcome, devices)
        finally:
            devices.close()
            if writer is not None:
                writer.close()
            if guard is not None:
                guard.unlink(missing_ok=True)


def _end_session(writer, outcome: str, devices: Devices) -> None:
    try:
        sessions = list(writer.record["metadata"].get("sessions") or [])
        if sessions:
            sessions[-1] |= {"ended": now_utc(), "outcome": outcome, "retries_total": devices.retries}
        extra = {"emulator": devices.bench.report()} if devices.bench is not None else {}
        writer.update_metadata(sessions=sessions, **extra)
    except (StoreError, OSError, KeyError):
        pass


def saturation_note(saturated: np.ndarray, valid: np.ndarray) -> str | None:
    """A note (a warning above 5 %) when valid pixels of a capture are saturated: ``saturated``
    (H, W, F, P) bool, ``valid`` (H, W); prefactor and reconstruct leave such pixels out."""
    hit = saturated.reshape(*valid.shape, -1).any(axis=-1) & valid
    count, total = int(hit.sum()), int(valid.sum())
    if count == 0 or total == 0:
        return None
    share = count / total
    return (f"{'warning' if share > 0.05 else 'note'}: {count} of {total} pixels ({100 * share:.3g} %) are saturated "
            f"in some measurement; prefactor and reconstruct leave them out. Shorten --shutter-us, or give several "
            f"(--shutter-us 1920 --shutter-us 480) to merge exposures (HDR)")


def _partial_message(writer, target: Path, output: Path) -> str:
    if writer is None:
        return "no store was created" + (f"; {str(output)!r} is untouched" if target != output else "")
    done = writer.done()
    again = "--resume in place of --overwrite" if target != output else "--resume"
    message = (f"the partial store {str(target)!r} keeps {int(done.sum())} of {done.size} frequencies; "
               f"continue with the same command and {again}")
    if target != output:
        message += f" (the previous store {str(output)!r} is untouched; the new one replaces it when complete)"
    return message


def _format_duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    if seconds < 172_800:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86_400:.1f} days"


def _plan_note(plan: CapturePlan, todo: int, kind: str) -> str:
    what = (f"{len(plan.delays_ns)} delays x " if plan.delays_ns is not None else "")
    shutters = ", ".join(f"{s} us" for s in plan.shutters_us)
    periods = ", ".join(f"{p / 1000:.1f} ms" for p in plan.frame_periods_us)
    note = (f"capture plan: {todo} of {len(plan.frequencies_mhz)} frequencies x {what}{len(plan.groups)} phase "
            f"step(s) x shutter {shutters}, {plan.frames} frames each"
            + (f" + {plan.dark_frames} dark" if plan.dark_frames else "")
            + f"; frame period {periods} (duty cycle {100 * plan.duty_cycle:.2f} %); "
              f"on hardware about {_format_duration(plan.hardware_seconds(todo))}")
    if kind == "sim":
        note += " (emulated: runs as fast as the emulator draws frames)"
    return note


def _metadata(rig: Rig, settings: CaptureSettings, plan: CapturePlan, devices: Devices) -> dict:
    sensor = rig.settings.sensor
    info = devices.camera.info
    reference = max(plan.shutters_us)
    meta = {
        "source": f"nlospipe capture, device {devices.kind}",
        "grid": volume_grid(rig).to_dict(),
        "gain_e_per_dn": sensor.conversion_gain_e_per_dn,
        "full_scale_dn": info.full_scale,
        "frames": settings.frames,
        "noise_model": "device frames (emulated)" if devices.kind == "sim" else "device frames",
        "integration_time_ms": reference / 1000.0,
        "camera_integration_us": reference + devices.camera.profile.integration_overhead_us,
        "shutters_us": list(plan.shutters_us),
        "frame_periods_us": list(plan.frame_periods_us),
        "duty_cycle": plan.duty_cycle,
        "phase_steps": [{"offset_deg": g.offset_deg, "phase_word": g.word(),
                         "phases_deg": [float(plan.phases_deg[i]) for i, _ in g.members]} for g in plan.groups],
        "dark_frames": plan.dark_frames,
        "outlier_sigma": settings.outlier_sigma,
        "estimated_hardware_s": plan.hardware_seconds(),
        "devices": devices.identity(),
    }
    if devices.kind == "sim":
        meta["exposure_scale"] = reference / (sensor.integration_time_ms * 1000.0)
    if plan.patch is not None:
        meta |= {"direct_time_ns": plan.patch.direct_centre_ns, "patch_rows": list(plan.patch.rows),
                 "patch_cols": list(plan.patch.cols)}
    return meta


# -- building the devices ------------------------------------------------------------------------
def profile_search_path(rig: Rig) -> tuple[Path, ...]:
    """Where the shipped profiles are looked for: ``./calib/devices``, then ``<rig folder>/../devices``."""
    return (Path("calib/devices"), Path(rig.base_dir) / ".." / "devices")


def usb_devices(rig: Rig, modulation_path=None, camera_path=None, port: str | None = None) -> Devices:
    """Drivers for the real hardware (not opened)."""
    from nlospipe.devices.camera import TofCamera
    from nlospipe.devices.modulation import ModulationUnit
    from nlospipe.devices.profiles import find_profile

    search = profile_search_path(rig)
    mod_profile, mod_source = find_profile(modulation_path, "modulation", search)
    cam_profile, cam_source = find_profile(camera_path, "camera", search)
    return Devices(ModulationUnit(mod_profile, port=port), TofCamera(cam_profile), "usb",
                   profile_sources={"modulation": mod_source, "camera": cam_source})


def sim_devices(rig: Rig, settings: CaptureSettings, modulation_path=None, camera_path=None, faults=(),
                progress=QUIET) -> tuple[Devices, object]:
    """Drivers wired to an emulated bench (not opened); returns them and the rendered scene (or None)."""
    from nlospipe.devices.camera import TofCamera
    from nlospipe.devices.emulators.bench import calibration_bench, scene_bench
    from nlospipe.devices.modulation import ModulationUnit
    from nlospipe.devices.profiles import find_profile

    search = profile_search_path(rig)
    mod_profile, mod_source = find_profile(modulation_path, "modulation", search)
    cam_profile, cam_source = find_profile(camera_path, "camera", search)
    seed = settings.seed or 0
    ambient = True if settings.ambient is None else settings.ambient
    rendered = None
    if settings.calibration:
        shutter = (settings.shutters_us or (default_shutter_us(rig, mod_profile),))[0]
        bench = calibration_bench(rig, shutter, seed=seed, ambient=ambient, faults=faults,
                                  modulation_profile=mod_profile, camera_profile=cam_profile)
    else:
        bench, rendered = scene_bench(rig, settings.scene or "letters", seed=seed, ambient=ambient,
                                      samples_per_voxel=settings.samples_per_voxel or 4, faults=faults,
                                      modulation_profile=mod_profile, camera_profile=cam_profile, progress=progress)
    devices = Devices(ModulationUnit(mod_profile, port=bench.serial_url, sleep=bench.clock),
                      TofCamera(cam_profile, backend=bench.usb_backend, sleep=bench.clock), "sim", bench,
                      {"modulation": mod_source, "camera": cam_source})
    return devices, rendered

