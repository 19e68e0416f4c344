"""The rig description: typed, frozen settings loaded strictly from a TOML file.

Coordinates are metres in a right-handed world frame. The rig files shipped in
``calib/rigs`` put the wall in the plane ``z = 0`` with its normal ``+z`` pointing
into the room, ``x`` horizontal and ``y`` up; any plane may be described.
Times are nanoseconds, frequencies MHz. See ``docs/rig.md`` for every key.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from nlospipe.strict import field_spec, load_dataclass, load_toml_dataclass, to_plain

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, kw_only=True)
class WallSettings:
    """The diffuse relay wall: a plane through ``origin`` with unit ``normal`` (into the room)."""

    origin: Vec3 = field_spec((0.0, 0.0, 0.0), unit="m", length=3, doc="a point of the wall plane")
    normal: Vec3 = field_spec((0.0, 0.0, 1.0), length=3, doc="wall normal, pointing into the room")
    albedo: float = field_spec(0.8, lo=0.0, hi=1.0, lo_open=True, doc="diffuse albedo of the wall")
    measured_map: Optional[str] = field_spec(
        None, doc="optional .npz with per-pixel 'points' and 'normals' (height, width, 3), path relative to "
                  "the rig file")

    def __post_init__(self):
        if np.linalg.norm(self.normal) < 1e-9:
            raise ValueError("normal must not be the zero vector")


@dataclass(frozen=True, kw_only=True)
class CameraSettings:
    """A pinhole ToF camera looking at the wall."""

    position: Vec3 = field_spec(unit="m", length=3)
    look_at: Vec3 = field_spec(unit="m", length=3, doc="point on the wall at the image centre")
    up: Vec3 = field_spec((0.0, 1.0, 0.0), length=3, doc="world direction that is up in the image")
    width_px: int = field_spec(lo=1, hi=4096)
    height_px: int = field_spec(lo=1, hi=4096)
    fov_deg: Optional[float] = field_spec(None, unit="deg", lo=0.1, hi=170.0, doc="horizontal field of view")
    focal_px: Optional[float] = field_spec(None, unit="px", lo=0.0, lo_open=True,
                                           doc="focal length (alternative to fov_deg)")
    principal_px: Optional[tuple[float, ...]] = field_spec(None, unit="px", length=2,
                                                           doc="principal point (cx, cy); default image centre")
    invalid_left: int = field_spec(0, unit="px", lo=0, hi=64)
    invalid_right: int = field_spec(0, unit="px", lo=0, hi=64)
    invalid_top: int = field_spec(0, unit="px", lo=0, hi=64)
    invalid_bottom: int = field_spec(0, unit="px", lo=0, hi=64)
    vignetting: bool = field_spec(
        True, doc="the lens's cos^4 fall-off applies (a camera imaging the wall); false for a scanned sensor "
                  "that sees every wall point on its axis, e.g. an imported capture")

    def __post_init__(self):
        if (self.fov_deg is None) == (self.focal_px is None):
            raise ValueError("give exactly one of fov_deg and focal_px")
        if self.invalid_left + self.invalid_right >= self.width_px:
            raise ValueError("invalid_left + invalid_right leave no valid column")
        if self.invalid_top + self.invalid_bottom >= self.height_px:
            raise ValueError("invalid_top + invalid_bottom leave no valid row")
        if np.linalg.norm(self.up) < 1e-9:
            raise ValueError("up must not be the zero vector")
        if np.linalg.norm(np.subtract(self.look_at, self.position)) < 1e-9:
            raise ValueError("look_at must differ from position")

    @property
    def focal_length_px(self) -> float:
        if self.focal_px is not None:
            return self.focal_px
        return 0.5 * self.width_px / np.tan(np.radians(self.fov_deg) / 2)


@dataclass(frozen=True, kw_only=True)
class LaserSettings:
    """The light source: laser diodes at ``origin`` lighting one ``spot`` on the wall."""

    origin: Vec3 = field_spec(unit="m", length=3)
    spot: Vec3 = field_spec(unit="m", length=3, doc="laser spot on the wall")
    optical_power_w: float = field_spec(0.75, unit="W", lo=0.0, hi=100.0, lo_open=True,
                                        doc="mean optical power while the shutter is open")
    wavelength_nm: float = field_spec(650.0, unit="nm", lo=200.0, hi=2000.0)
    pulse_fwhm_ns: float = field_spec(2.5, unit="ns", lo=0.0, hi=50.0, lo_open=True)


@dataclass(frozen=True, kw_only=True)
class VolumeSettings:
    """The hidden-volume box (world axis aligned) and its voxel size."""

    min_corner: Vec3 = field_spec(unit="m", length=3)
    max_corner: Vec3 = field_spec(unit="m", length=3)
    voxel_size_m: float = field_spec(unit="m", lo=0.001, hi=1.0)

    def __post_init__(self):
        if any(hi <= lo for lo, hi in zip(self.min_corner, self.max_corner)):
            raise ValueError("max_corner must exceed min_corner on every axis")


@dataclass(frozen=True, kw_only=True)
class PMDSettings:
    """Modulation frequencies, phases and the time bins of the correlation matrix C."""

    frequency_start_mhz: float = field_spec(unit="MHz", lo=1.0, hi=180.0)
    frequency_stop_mhz: float = field_spec(unit="MHz", lo=1.0, hi=180.0)
    frequency_step_mhz: float = field_spec(unit="MHz", lo=0.0, hi=180.0, lo_open=True)
    phases_deg: tuple[float, ...] = field_spec((0.0, 90.0), unit="deg", lo=0.0, hi=360.0)
    time_start_ns: float = field_spec(unit="ns", lo=0.0, hi=1e4, doc="centre of time bin 0")
    time_step_ns: float = field_spec(unit="ns", lo=0.0, hi=100.0, lo_open=True)
    time_bins: int = field_spec(lo=2, hi=100000)
    correlation: str = field_spec("measured", choices=("measured", "harmonic"),
                                  doc="simulator's correlation model: the measured matrix or a harmonic model")
    correlation_file: Optional[str] = field_spec(None,
                                                 doc=".npz with the measured correlation, relative to the rig file")

    def __post_init__(self):
        if self.frequency_stop_mhz < self.frequency_start_mhz:
            raise ValueError("frequency_stop_mhz must be >= frequency_start_mhz")
        span = (self.frequency_stop_mhz - self.frequency_start_mhz) / self.frequency_step_mhz
        if abs(span - round(span)) > 1e-6:
            raise ValueError("frequency_stop_mhz - frequency_start_mhz must be a whole number of frequency_step_mhz")
        if not self.phases_deg:
            raise ValueError("phases_deg must not be empty")
        if self.correlation == "measured" and not self.correlation_file:
            raise ValueError("correlation = 'measured' needs correlation_file")

    @property
    def frequencies_mhz(self) -> np.ndarray:
        count = int(round((self.frequency_stop_mhz - self.frequency_start_mhz) / self.frequency_step_mhz)) + 1
        return self.frequency_start_mhz + self.frequency_step_mhz * np.arange(count)

    @property
    def time_ns(self) -> np.ndarray:
        """Centres of the time bins (ns)."""
        return self.time_start_ns + self.time_step_ns * np.arange(self.time_bins)

    @property
    def measurement_count(self) -> int:
        return len(self.frequencies_mhz) * len(self.phases_deg)


@dataclass(frozen=True, kw_only=True)
class SensorSettings:
    """Photometric properties of the PMD sensor (defaults: a PMD PhotonICs 19k-class pixel)."""

    pixel_pitch_um: float = field_spec(45.0, unit="um", lo=0.1, hi=1000.0)
    f_number: float = field_spec(1.2, lo=0.5, hi=64.0)
    quantum_efficiency: float = field_spec(0.3, lo=0.0, hi=1.0, lo_open=True)
    demodulation_contrast: float = field_spec(0.4, lo=0.0, hi=1.0, lo_open=True,
                                              doc="peak correlation amplitude of the harmonic model")
    full_well_e: float = field_spec(100000.0, unit="e-", lo=1.0, hi=1e9)
    read_noise_e: float = field_spec(30.0, unit="e-", lo=0.0, hi=1e6)
    adc_bits: int = field_spec(12, lo=4, hi=24)
    integration_time_ms: float = field_spec(10.0, unit="ms", lo=0.001, hi=10000.0)

    @property
    def conversion_gain_e_per_dn(self) -> float:
        """Electrons per ADC count: the full well spans the ADC range."""
        return self.full_well_e / (2**self.adc_bits - 1)


@dataclass(frozen=True, kw_only=True)
class AmbientSettings:
    """Room light reaching the imaged wall patch, in the sensor's spectral band."""

    irradiance_w_m2: float = field_spec(0.01, unit="W/m^2", lo=0.0, hi=1000.0)
    wavelength_nm: float = field_spec(600.0, unit="nm", lo=200.0, hi=2000.0,
                                      doc="effective wavelength for the photon count")


@dataclass(frozen=True, kw_only=True)
class RigSettings:
    """A whole rig: wall, camera, laser, hidden volume, PMD and sensor settings."""

    name: str = field_spec()
    wall: WallSettings = field_spec(WallSettings())
    camera: CameraSettings = field_spec()
    laser: LaserSettings = field_spec()
    volume: VolumeSettings = field_spec()
    pmd: PMDSettings = field_spec()
    sensor: SensorSettings = field_spec(SensorSettings())
    ambient: AmbientSettings = field_spec(AmbientSettings())
    description: str = field_spec("")

    def __post_init__(self):
        normal = np.asarray(self.wall.normal, float) / np.linalg.norm(self.wall.normal)
        corners = np.array([[x, y, z] for x in (self.volume.min_corner[0], self.volume.max_corner[0])
                            for y in (self.volume.min_corner[1], self.volume.max_corner[1])
                            for z in (self.volume.min_corner[2], self.volume.max_corner[2])], float)
        if float(((corners - np.asarray(self.wall.origin, float)) @ normal).max()) <= 0:
            raise ValueError("volume: the hidden-volume box lies behind the wall; it must be in front of it, on the "
                             "side the wall's normal points to (z > 0 for the wall z = 0 with normal +z)")


@dataclass(frozen=True)
class Rig:
    """Rig settings plus the folder that relative file references resolve against."""

    settings: RigSettings
    base_dir: Path = Path(".")

    def resolve(self, relative: str) -> Path:
        path = Path(relative)
        return path if path.is_absolute() else (self.base_dir / path)

    def to_dict(self) -> dict:
        """Plain, JSON-able form with file references made absolute (for store attributes)."""
        plain = to_plain(self.settings)
        for section, key in (("pmd", "correlation_file"), ("wall", "measured_map")):
            if plain[section][key]:
                plain[section][key] = str(self.resolve(plain[section][key]).resolve())
        return plain


def rig_from_dict(mapping: dict, base_dir: Path | str = ".") -> Rig:
    """Validate a plain mapping (a parsed rig file or a store's ``rig`` attribute)."""
    return Rig(load_dataclass(RigSettings, mapping), Path(base_dir))


def load_rig(path: str | Path) -> Rig:
    """Read and strictly validate a rig TOML file; errors name the offending key."""
    path = Path(path)
    return Rig(load_toml_dataclass(RigSettings, path, "rig file"), path.parent)

