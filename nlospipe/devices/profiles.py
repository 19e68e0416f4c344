"""Device profiles: what a driver needs to find, talk to and protect one device.

A profile is a TOML file in ``calib/devices/`` loaded strictly (unknown keys and values out
of range are errors naming the key, :mod:`nlospipe.strict`). ``kind`` says which device the
file describes. The defaults of the dataclasses below are the shipped profiles
``calib/devices/modulation-unit.toml`` and ``calib/devices/tof-camera.toml`` (a test keeps
them equal), so a driver also works with no file at all. See ``docs/devices.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from nlospipe.errors import SettingsError
from nlospipe.strict import field_spec, load_toml_dataclass, read_toml, to_plain


@dataclass(frozen=True, kw_only=True)
class ModulationProfile:
    """The modulation control unit (frequency synthesiser, phase shifter, laser shutter).

    The serial framing is fixed by the unit's protocol: 8 data bits, no parity, 1 stop bit.
    """

    kind: str = field_spec("modulation", choices=("modulation",))
    name: str = field_spec("Diffuse Mirrors modulation unit", doc="label used in messages and metadata")
    port: str = field_spec("/dev/ttyUSB0", doc="serial device (COM6 on Windows) or a pyserial URL")
    baud: int = field_spec(57600, unit="baud", lo=300, hi=4_000_000)
    write_timeout_s: float = field_spec(1.0, unit="s", lo=0.001, hi=60.0,
                                        doc="a command not accepted within this time is a serial timeout")
    clock_mhz: float = field_spec(600.0, unit="MHz", lo=1.0, hi=10_000.0, doc="synthesiser sample clock")
    idle_frequency_mhz: float = field_spec(31.0, unit="MHz", lo=1.0, hi=180.0,
                                           doc="frequency set between bursts and on close (the unit's power-on idle)")
    frequency_min_mhz: float = field_spec(1.0, unit="MHz", lo=0.0, lo_open=True, hi=10_000.0)
    frequency_max_mhz: float = field_spec(180.0, unit="MHz", lo=0.0, lo_open=True, hi=10_000.0)
    shutter_min_us: int = field_spec(3, unit="us", lo=1, hi=0xFFFF)
    shutter_max_us: int = field_spec(1920, unit="us", lo=1, hi=0xFFFF)
    duty_cycle_max: float = field_spec(0.04, lo=0.0, lo_open=True, hi=1.0,
                                       doc="laser-on fraction the diodes tolerate; a plan must stay strictly below")
    retries: int = field_spec(3, lo=0, hi=100, doc="re-opens and re-sends after a failed write")
    retry_delay_s: float = field_spec(0.5, unit="s", lo=0.0, hi=60.0)

    def __post_init__(self):
        if self.frequency_max_mhz <= self.frequency_min_mhz:
            raise ValueError("frequency_max_mhz must exceed frequency_min_mhz")
        if self.shutter_max_us < self.shutter_min_us:
            raise ValueError("shutter_max_us must be >= shutter_min_us")
        if self.frequency_max_mhz >= self.clock_mhz / 2:
            raise ValueError("frequency_max_mhz must stay below half of clock_mhz (synthesiser Nyquist limit)")
        if not self.frequency_min_mhz <= self.idle_frequency_mhz <= self.frequency_max_mhz:
            raise ValueError("idle_frequency_mhz must lie within the frequency limits")


@dataclass(frozen=True, kw_only=True)
class CameraProfile:
    """A ToF camera behind a USB bridge speaking nlospipe's camera protocol (``docs/devices.md``)."""

    kind: str = field_spec("camera", choices=("camera",))
    name: str = field_spec("generic USB ToF bridge (nlospipe protocol v1)")
    vendor_id: int = field_spec(0x1209, lo=0, hi=0xFFFF, doc="USB idVendor used for discovery")
    product_id: int = field_spec(0x0001, lo=0, hi=0xFFFF, doc="USB idProduct used for discovery")
    serial: str = field_spec("", doc="USB serial number to pick one of several cameras; empty: the first found")
    interface: int = field_spec(0, lo=0, hi=255)
    endpoint_in: int = field_spec(0x81, lo=0x81, hi=0x8F, doc="bulk IN endpoint address of the frame stream")
    control_timeout_ms: int = field_spec(1000, unit="ms", lo=1, hi=600_000)
    frame_timeout_ms: int = field_spec(2000, unit="ms", lo=1, hi=600_000,
                                       doc="slack on top of the frames' own duration before a read times out")
    frames_per_transfer: int = field_spec(32, lo=1, hi=4096, doc="frames requested per bulk read")
    integration_overhead_us: int = field_spec(12, unit="us", lo=0, hi=100_000,
                                              doc="added to the laser shutter to get the camera's integration time")
    retries: int = field_spec(3, lo=0, hi=100, doc="re-reads / reconnects of one burst before giving up")
    retry_delay_s: float = field_spec(1.0, unit="s", lo=0.0, hi=600.0)


PROFILE_CLASSES = {"modulation": ModulationProfile, "camera": CameraProfile}
DEFAULT_FILES = {"modulation": "modulation-unit.toml", "camera": "tof-camera.toml"}
"""File names of the shipped profiles in ``calib/devices``."""


def load_profile(path: str | Path, kind: str):
    """Read and strictly validate a device profile of ``kind`` ('modulation' or 'camera')."""
    path = Path(path)
    cls = PROFILE_CLASSES[kind]
    mapping = read_toml(path, "device profile")
    if mapping.get("kind", kind) != kind:
        raise SettingsError(f"device profile {str(path)!r}: kind = {mapping.get('kind')!r}, but a {kind!r} "
                            f"profile is needed here")
    return load_toml_dataclass(cls, path, "device profile", mapping)


def find_profile(path: str | Path | None, kind: str, search: tuple[Path, ...] = ()) -> tuple[object, str]:
    """The profile at ``path``; without one, the shipped file found in ``search`` folders, else the defaults.

    Returns the profile and where it came from (a path or ``"built-in defaults"``).
    """
    if path is not None:
        return load_profile(path, kind), str(path)
    for folder in search:
        candidate = Path(folder) / DEFAULT_FILES[kind]
        if candidate.is_file():
            return load_profile(candidate, kind), str(candidate)
    return PROFILE_CLASSES[kind](), "built-in defaults"


def profile_dict(profile) -> dict:
    """Plain form of a profile (for store metadata)."""
    return to_plain(profile)
