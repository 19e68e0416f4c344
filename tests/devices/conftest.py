"""Fixtures for the device tests: an emulated bench on the small rig (rendered once per session)."""

from __future__ import annotations

import pytest

from nlospipe.devices.camera import TofCamera
from nlospipe.devices.modulation import ModulationUnit
from nlospipe.devices.profiles import CameraProfile, ModulationProfile


@pytest.fixture(scope="session")
def small_rendered(small_rig):
    from nlospipe.simulator import rig_sim

    return rig_sim.render_scene(small_rig, "letters", 0)


@pytest.fixture
def make_bench(small_rig, small_rendered):
    """``make_bench(faults=..., **profile overrides)`` -> (bench, unit driver, camera driver), unopened."""
    from nlospipe.devices.emulators.bench import SimBench
    from nlospipe.devices.emulators.sources import SceneSource

    benches = []

    def make(faults=(), camera_profile=None, modulation_profile=None, seed=0):
        source = SceneSource(small_rig, small_rendered, small_rig.settings.sensor.integration_time_ms * 1000.0)
        cam_profile = camera_profile or CameraProfile(retry_delay_s=0.0)
        mod_profile = modulation_profile or ModulationProfile(retry_delay_s=0.0)
        bench = SimBench(small_rig, source, seed=seed, faults=faults, modulation_profile=mod_profile,
                         camera_profile=cam_profile)
        benches.append(bench)
        unit = ModulationUnit(mod_profile, port=bench.serial_url, sleep=bench.clock)
        camera = TofCamera(cam_profile, backend=bench.usb_backend, sleep=bench.clock)
        return bench, unit, camera

    yield make
    for bench in benches:
        bench.close()
