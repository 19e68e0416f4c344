"""An emulated bench: the modulation unit and the camera of one rig, wired together.

The camera's frames depend on the unit's state (frequency, phase word, shutter), so both
emulators share one :class:`~.modulation.ModulationUnitEmulator`. The drivers reach them as
they reach hardware: the unit through the pyserial URL :attr:`SimBench.serial_url`, the
camera through ``usb.core.find(backend=SimBench.usb_backend, ...)``.
"""

from __future__ import annotations

from nlospipe.devices.emulators.camera import EmulatedCamera, EmulatedUsbBackend
from nlospipe.devices.emulators.faults import parse_faults
from nlospipe.devices.emulators.modulation import ModulationUnitEmulator, register, unregister
from nlospipe.devices.profiles import CameraProfile, ModulationProfile


class VirtualClock:
    """Stands in for ``time.sleep`` in the drivers' retry waits: time passes, nobody waits."""

    def __init__(self):
        self.slept_s = 0.0

    def __call__(self, seconds: float) -> None:
        self.slept_s += max(0.0, float(seconds))


class SimBench:
    """Both emulated devices for one rig and one light source (:mod:`.sources`)."""

    def __init__(self, rig, source, *, seed: int = 0, faults=(), modulation_profile: ModulationProfile | None = None,
                 camera_profile: CameraProfile | None = None):
        self.faults = parse_faults(faults)
        modulation_profile = modulation_profile or ModulationProfile()
        self.camera_profile = camera_profile or CameraProfile()
        self.unit = ModulationUnitEmulator(modulation_profile.clock_mhz, modulation_profile.idle_frequency_mhz,
                                           self.faults)
        self.serial_url = register(self.unit)
        self.camera = EmulatedCamera(self.camera_profile, rig, source, self.unit, seed=seed, faults=self.faults)
        self.usb_backend = EmulatedUsbBackend(self.camera)
        self.clock = VirtualClock()

    def report(self) -> dict:
        """What happened on the bench (for metadata and tests)."""
        return {"serial_commands": len(self.unit.commands), "serial_errors": list(self.unit.errors[:10]),
                "frames_generated": self.camera.frames_generated, "frames_sent": self.camera.frames_sent,
                "duty_violations": self.camera.duty_violations, "faults": [str(f) for f in self.faults],
                "unknown_frequencies_mhz": sorted(self.camera.source.unknown_frequencies),
                "camera_log": list(self.camera.log[:20]), "virtual_wait_s": self.clock.slept_s}

    def close(self) -> None:
        unregister(self.unit)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def scene_bench(rig, scene: str, *, seed: int = 0, ambient: bool = True, samples_per_voxel: int = 4, faults=(),
                modulation_profile=None, camera_profile=None, progress=None) -> tuple[SimBench, object]:
    """A bench whose camera sees ``scene`` (rendered once, as ``simulate capture`` does).

    Returns the bench and the rendered scene (its ``truth`` goes into the capture store).
    """
    import numpy as np

    from nlospipe.devices.emulators.sources import SceneSource
    from nlospipe.rig.geometry import wall_map
    from nlospipe.simulator import rig_sim

    n_pixels = int(np.count_nonzero(wall_map(rig).valid))
    if progress is not None:
        with progress.task(f"rendering {scene} for the emulated camera", total=n_pixels) as advance:
            rendered = rig_sim.render_scene(rig, scene, seed, samples_per_voxel, ambient, True, advance)
    else:
        rendered = rig_sim.render_scene(rig, scene, seed, samples_per_voxel, ambient, True)
    source = SceneSource(rig, rendered, rig.settings.sensor.integration_time_ms * 1000.0)
    return SimBench(rig, source, seed=seed, faults=faults, modulation_profile=modulation_profile,
                    camera_profile=camera_profile), rendered


def calibration_bench(rig, shutter_us: float, *, seed: int = 0, ambient: bool = True, faults=(),
                      modulation_profile=None, camera_profile=None) -> SimBench:
    """A bench whose camera sees the directly lit calibration patch, attenuated for ``shutter_us``."""
    from nlospipe.devices.emulators.sources import CalibrationSource

    return SimBench(rig, CalibrationSource(rig, shutter_us, ambient), seed=seed, faults=faults,
                    modulation_profile=modulation_profile, camera_profile=camera_profile)
