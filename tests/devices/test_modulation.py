"""The modulation unit: protocol encoding, limits checked before sending, retries, profiles."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import tomllib

from nlospipe.devices.errors import DeviceAbsentError, DeviceLimitError, DeviceTimeoutError
from nlospipe.devices.modulation import (
    check_duty_cycle,
    encode_frequency,
    encode_phase,
    encode_shutter,
    frame_period_for_duty,
    phase_word,
    phase_word_delay_ns,
    tuned_frequency_mhz,
    tuning_word,
)
from nlospipe.devices.profiles import CameraProfile, ModulationProfile, find_profile, load_profile, profile_dict
from nlospipe.errors import SettingsError

DEVICES = Path(__file__).resolve().parents[2] / "calib" / "devices"


def original_phase_word(f_mhz: float, delay_ns: float) -> int:
    """capturetool2's set_delay, with the delay as a time:
    ``0x3FFF & (unsigned short)(f * 1e6 * t * 16384 + 0.5 + 0x200000)``."""
    return 0x3FFF & int(f_mhz * 1e6 * delay_ns * 1e-9 * 16384 + 0.5 + 0x200000)


def test_tuning_words_by_hand():
    assert tuning_word(10.0, 600.0) == 0x4444444            # 2^32 / 60 = 71582788.27
    assert encode_frequency(tuning_word(10.0, 600.0)) == b"F 4444444\n"
    assert tuning_word(120.0, 600.0) == 0x33333333          # 2^32 / 5
    assert tuning_word(31.0, 600.0) == round(2**32 * 31 / 600)
    for f in (1.0, 10.5, 63.25, 180.0):
        assert abs(tuned_frequency_mhz(tuning_word(f, 600.0), 600.0) - f) <= 0.5 * 600 / 2**32


def test_phase_words_by_hand_and_against_the_original_formula():
    assert phase_word(10.0, 25.0) == 4096                   # a quarter of the 100 ns period
    assert phase_word(10.0, -25.0) == 12288                 # wraps: -1/4 period = 3/4
    assert phase_word(10.0, 100.0) == 0                     # one whole period
    assert encode_phase(4096) == b"P 1000\n"
    for f, d in ((10.0, 7.3), (63.5, 41.17), (120.0, 65.2), (120.0, -3.1), (17.0, 0.0)):
        assert phase_word(f, d) == original_phase_word(f, d)
        realised = phase_word_delay_ns(phase_word(f, d), f)
        period = 1e3 / f
        assert abs((realised - d + period / 2) % period - period / 2) <= 0.5 * period / 16384 + 1e-12


def test_shutter_command_and_duty_cycle():
    assert encode_shutter(1920) == b"S 780\n"
    assert frame_period_for_duty(1920, 4, 0.04) == 192_000
    profile = ModulationProfile()
    check_duty_cycle(profile, 1920, 192_001, 4)
    with pytest.raises(DeviceLimitError, match="duty cycle 4.00 %"):
        check_duty_cycle(profile, 1920, 192_000, 4)          # exactly 4 % is not below the limit


def test_driver_sends_the_protocol(make_bench):
    bench, unit, _ = make_bench()
    unit.open()
    f = unit.set_frequency(10.0)
    unit.set_delay(f, 25.0)
    unit.set_shutter(1000, frame_period_us=200_000, subframes=4)
    unit.set_frequency(10.0)                                # unchanged: not re-sent
    unit.close()                                            # idles at 31 MHz
    assert bench.unit.commands == ["Q", "F 4444444", "P 1000", "S 3E8", f"F {tuning_word(31.0, 600.0):X}"]
    assert bench.unit.errors == [] and bench.unit.quiet
    assert math.isclose(bench.unit.frequency_mhz, tuned_frequency_mhz(tuning_word(31.0, 600.0), 600.0))
    assert bench.unit.phase_word == 4096 and bench.unit.shutter_us == 1000


@pytest.mark.parametrize("call, match", [
    (lambda u: u.set_frequency(0.5), "0.5 MHz is outside"),
    (lambda u: u.set_frequency(180.5), "180.5 MHz is outside"),
    (lambda u: u.set_shutter(2, frame_period_us=1e6, subframes=4), "shutter 2 us is outside"),
    (lambda u: u.set_shutter(1921, frame_period_us=1e6, subframes=4), "shutter 1921 us is outside"),
    (lambda u: u.set_shutter(1000, frame_period_us=100_000, subframes=4), "duty cycle 4.00 %"),
])
def test_limits_are_checked_before_anything_is_sent(make_bench, call, match):
    bench, unit, _ = make_bench()
    unit.open()
    sent = list(bench.unit.commands)
    with pytest.raises(DeviceLimitError, match=match):
        call(unit)
    assert bench.unit.commands == sent                      # nothing reached the unit


def test_serial_timeout_is_retried_and_the_state_restored(make_bench):
    bench, unit, _ = make_bench(faults=["serial-timeout@2x2"])   # writes 0: Q, 1: F, 2 and 3 time out
    unit.open()
    f = unit.set_frequency(20.0)
    unit.set_delay(f, 10.0)                                 # write 2 fails, 3 fails, then it goes through
    assert unit.retries_used == 2 and "write timeout" in unit.last_fault
    assert bench.unit.tuning_word == tuning_word(20.0, 600.0)
    assert bench.unit.phase_word == phase_word(f, 10.0)
    assert bench.unit.opens == 3                            # re-opened after each failure
    assert bench.unit.commands[-3:] == ["Q", f"F {tuning_word(20.0, 600.0):X}", f"P {phase_word(f, 10.0):X}"]


def test_persistent_serial_timeout_gives_a_clear_error_after_bounded_retries(make_bench):
    bench, unit, _ = make_bench(faults=["serial-timeout@1x*"])
    unit.open()
    with pytest.raises(DeviceTimeoutError, match=r"did not accept 'F 4444444' .* after 4 tries.*write timeout"):
        unit.set_frequency(10.0)
    assert bench.unit.writes == 1 + 4                       # Q, then retries + 1 attempts


def test_absent_port(make_bench):
    bench, unit, _ = make_bench(faults=["serial-absent"])
    with pytest.raises(DeviceAbsentError, match="cannot open the modulation unit .* after 4 tries"):
        unit.open()
    assert bench.unit.opens == 4


def test_wrong_baud_rate_garbles_every_line(make_bench):
    bench, _, _ = make_bench()
    from nlospipe.devices.modulation import ModulationUnit

    unit = ModulationUnit(ModulationProfile(baud=9600), port=bench.serial_url)
    unit.open()
    unit.set_frequency(10.0)
    assert bench.unit.commands == [] and len(bench.unit.errors) == 2


def test_shipped_profiles_equal_the_built_in_defaults():
    for kind, cls, name in (("modulation", ModulationProfile, "modulation-unit.toml"),
                            ("camera", CameraProfile, "tof-camera.toml")):
        loaded = load_profile(DEVICES / name, kind)
        assert loaded == cls()
        assert set(tomllib.loads((DEVICES / name).read_text())) == set(profile_dict(cls()))
    profile, source = find_profile(None, "camera", (Path("/nonexistent"),))
    assert profile == CameraProfile() and source == "built-in defaults"


@pytest.mark.parametrize("text, match", [
    ('kind = "modulation"\nbaudrate = 57600\n', "unknown key 'baudrate'"),
    ('kind = "modulation"\nshutter_max_us = 70000\n', "shutter_max_us: 70000 us is out of range"),
    ('kind = "modulation"\nfrequency_max_mhz = 400.0\n', "Nyquist"),
    ('kind = "camera"\n', "kind = 'camera', but a 'modulation' profile"),
    ('kind = "modulation"\nretries = true\n', "retries: expected a number"),
])
def test_profiles_are_strict(tmp_path, text, match):
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(SettingsError, match=match):
        load_profile(path, "modulation")


def test_camera_profile_hex_ids(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('kind = "camera"\nvendor_id = 0x1c28\nproduct_id = 0xC012\nendpoint_in = 0x82\n')
    profile = load_profile(path, "camera")
    assert (profile.vendor_id, profile.product_id, profile.endpoint_in) == (0x1C28, 0xC012, 0x82)
    path.write_text('kind = "camera"\nendpoint_in = 0x01\n')
    with pytest.raises(SettingsError, match="endpoint_in"):
        load_profile(path, "camera")
