"""The ToF camera driver against the emulated camera: discovery, control, frames, validation, faults."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from nlospipe.devices import camera as proto
from nlospipe.devices.camera import Roi, difference_images, parse_frames
from nlospipe.devices.errors import DeviceAbsentError, DeviceError, DeviceLimitError, FrameError
from nlospipe.devices.profiles import CameraProfile

PERIOD = 200_000


def lit(unit, camera, frequency=10.0, shutter=1000, delay=0.0):
    f = unit.set_frequency(frequency)
    unit.set_delay(f, delay)
    unit.set_shutter(shutter, frame_period_us=PERIOD, subframes=4)
    camera.configure(integration_us=shutter + 12, frame_period_us=PERIOD, illumination=True)


def opened(make_bench, **kw):
    bench, unit, camera = make_bench(**kw)
    camera.open()
    unit.open()
    return bench, unit, camera


def test_frame_header_layout():
    assert proto.HEADER_BYTES == 56 and proto.HEADER_CRC_SPAN == 52
    assert proto.HEADER_DTYPE.fields["payload_crc32"][1] == 48
    assert proto.frame_dtype(18, 24, 4).itemsize == 56 + 4 * 18 * 24 * 2
    assert struct.calcsize(proto.INFO_FORMAT) == 64 and struct.calcsize(proto.STATUS_FORMAT) == 16


def test_difference_images_by_hand():
    sub = np.array([[[[100]], [[50]], [[40]], [[4095]]]], np.uint16)      # one frame, one pixel
    diff, total, sat = difference_images(sub, 4095)
    assert diff[0, :, 0, 0].tolist() == [60, 50 - 4095]
    assert total[0, :, 0, 0].tolist() == [140, 4145]
    assert sat[0, :, 0, 0].tolist() == [False, True]


def test_discovery_info_and_identity(make_bench, small_rig):
    bench, unit, camera = opened(make_bench)
    info = camera.info
    assert (info.width, info.height, info.subframes, info.adc_bits) == (24, 18, 4, 12)
    ident = camera.identity()
    assert ident["usb_id"] == "1209:0001" and ident["serial"] == "NLSIM0001"
    assert ident["usb_strings"]["serial_number"] == "NLSIM0001" and ident["usb_strings"]["manufacturer"] == "nlospipe"
    status = camera.status()
    assert 29.0 < status.temperature_c < 36.0 and not status.streaming


def test_discovery_by_profile_ids_and_serial(make_bench):
    bench, _, _ = make_bench()
    from nlospipe.devices.camera import TofCamera

    for profile in (CameraProfile(product_id=0x0002, retries=1, retry_delay_s=0.0),
                    CameraProfile(serial="OTHER", retries=0)):
        camera = TofCamera(profile, backend=bench.usb_backend, sleep=bench.clock)
        with pytest.raises(DeviceAbsentError, match="no camera with USB id 1209:000"):
            camera.open()
    TofCamera(CameraProfile(serial="NLSIM0001"), backend=bench.usb_backend).open().close()


def test_absent_at_start_is_retried_then_a_clear_error(make_bench):
    bench, _, camera = make_bench(faults=["usb-absent"])
    with pytest.raises(DeviceAbsentError, match=r"answered after 4 tries.*lsusb"):
        camera.open()
    assert bench.camera.discoveries == 4
    bench, _, camera = make_bench(faults=["usb-absent@0x2"])      # plugged in during the retries
    camera.open()
    assert bench.camera.discoveries == 3


def test_configure_limits(make_bench):
    _, _, camera = opened(make_bench)
    with pytest.raises(DeviceLimitError, match="integration time 30000 us"):
        camera.configure(integration_us=30_000)
    with pytest.raises(DeviceLimitError, match="frame period 10 us"):
        camera.configure(frame_period_us=10)
    with pytest.raises(DeviceLimitError, match="does not fit"):
        camera.configure(roi=Roi(10, 20, 9, 5))


def test_frames_follow_the_unit_and_are_deterministic(make_bench, small_rig, small_rendered):
    bench, unit, camera = opened(make_bench)
    lit(unit, camera, 10.0, 1000)
    a = camera.acquire(20)
    b = camera.acquire(10, first_index=10)
    assert np.array_equal(a.subframes[10:], b.subframes)           # noise depends on the frame index only
    assert a.frame_index.tolist() == list(range(20)) and a.illumination.all()
    assert np.all(np.diff(a.timestamp_us.astype(np.int64)) == PERIOD)
    lit(unit, camera, 15.0, 1000)
    assert not np.array_equal(camera.acquire(20).subframes, a.subframes)
    assert bench.report()["serial_errors"] == [] and bench.camera.duty_violations == 0


def test_border_pixels_carry_junk_the_host_must_mask(make_bench, small_rig):
    _, unit, camera = opened(make_bench)
    lit(unit, camera)
    sub = camera.acquire(2).subframes
    cam = small_rig.settings.camera
    assert (sub[:, 0:2, 0, :] == 4095).all() and (sub[:, 2:4, 0, :] == 0).all()            # invalid_top = 1
    assert (sub[:, 0, :, 0] == 4095).all() and (sub[:, 0, :, cam.width_px - 1] == 4095).all()
    assert (sub[:, 0, 1:, 1:-1] < 4095).all()


def test_emulated_frames_have_the_simulators_mean_and_variance(make_bench, small_rig, small_rendered):
    """Sub-frame pairs reproduce the simulator's tap model: mean D and the per-frame variance of A - B."""
    from nlospipe.forward.taps import TapModel

    _, unit, camera = opened(make_bench)
    fi = 4
    shutter = 1000
    lit(unit, camera, float(small_rig.settings.pmd.frequencies_mhz[fi]), shutter)
    diff, total, _ = difference_images(camera.acquire(200).subframes, 4095)
    scale = shutter / (small_rig.settings.sensor.integration_time_ms * 1000)
    taps = TapModel.from_sensor(small_rig.settings.sensor)
    rows, cols = small_rendered.pixel_index.T
    expected = small_rendered.difference_e[:, 2 * fi:2 * fi + 2].T * scale / taps.gain_e_per_dn       # (2, N) DN
    electrons = (small_rendered.signal_e + small_rendered.ambient_e) * scale
    model_var = taps.frame_variance_dn2(electrons)
    measured = diff.mean(axis=0)[:, rows, cols]
    z = (measured - expected) / np.sqrt(model_var / 200)
    assert abs(z.mean()) < 5 / np.sqrt(z.size) and 0.9 < z.std() < 1.1
    ratio = diff.var(axis=0, ddof=1)[:, rows, cols].mean() / model_var.mean()
    assert 0.95 < ratio < 1.05
    assert np.allclose(total.mean(axis=0)[:, rows, cols].mean(), electrons.mean() / taps.gain_e_per_dn, rtol=0.01)


@pytest.mark.parametrize("fault", ["usb-disconnect@25", "short-frame@25", "corrupt-header@25", "usb-timeout@25"])
def test_transient_faults_are_retried_and_give_the_same_frames(make_bench, fault):
    _, unit, camera = opened(make_bench)
    lit(unit, camera)
    clean = camera.acquire(40)
    bench, unit, camera = opened(make_bench, faults=[fault])
    lit(unit, camera)
    again = camera.acquire(40)
    assert camera.retries_used == 1 and camera.last_fault
    assert np.array_equal(clean.subframes, again.subframes)
    assert np.array_equal(clean.frame_index, again.frame_index)


def test_disconnect_for_good_ends_with_a_clear_error(make_bench):
    bench, unit, camera = opened(make_bench, faults=["usb-disconnect@5x*"])
    lit(unit, camera)
    with pytest.raises(DeviceError, match="reading 20 frames failed after 4 tries; last fault: no camera"):
        camera.acquire(20)
    assert camera.retries_used == 2      # the disconnect, then the failed re-discovery (itself retried 4 times)


def test_stalled_request_is_an_error_not_a_retry(make_bench):
    bench, _, camera = opened(make_bench)
    with pytest.raises(DeviceError, match="rejected the request"):
        camera._control_out(proto.START, 0, struct.pack("<III", 5000, 0, 1), "starting a huge burst")
    assert "stalled request 0x20" in bench.camera.log[-1]


def _frames(n=3, rows=2, cols=3, tag=7, first=0):
    dtype = proto.frame_dtype(rows, cols, 4)
    frames = np.zeros(n, dtype)
    h = frames["header"]
    h["magic"], h["version"], h["header_bytes"], h["burst_tag"] = b"NLTF", 1, 56, tag
    h["frame_index"] = first + np.arange(n)
    h["rows"], h["cols"], h["subframes"], h["payload_bytes"] = rows, cols, 4, dtype.itemsize - 56
    frames["payload"] = np.arange(frames["payload"].size, dtype=np.uint16).reshape(frames["payload"].shape)
    raw = bytearray(frames.tobytes())
    for i in range(n):
        s = i * dtype.itemsize
        raw[s + 48:s + 52] = struct.pack("<I", zlib.crc32(raw[s + 56:s + dtype.itemsize]))
        raw[s + 52:s + 56] = struct.pack("<I", zlib.crc32(raw[s:s + 52]))
    return raw, dtype.itemsize


def test_parse_frames_accepts_good_frames():
    raw, _ = _frames()
    frames = parse_frames(bytes(raw), Roi(0, 0, 2, 3), 4, 7, 0)
    assert frames["header"]["frame_index"].tolist() == [0, 1, 2]


@pytest.mark.parametrize("damage, match", [
    (lambda raw, size: raw[:-10], "short frame"),
    (lambda raw, size: b"NLTX" + raw[4:], "corrupt frame header .*magic"),
    (lambda raw, size: raw[:20] + bytes([raw[20] ^ 1]) + raw[21:], "corrupt frame header .*CRC"),
    (lambda raw, size: raw[:size - 1] + bytes([raw[size - 1] ^ 1]) + raw[size:], "payload CRC-32"),
])
def test_parse_frames_rejects_damage(damage, match):
    raw, size = _frames()
    with pytest.raises(FrameError, match=match):
        parse_frames(damage(bytes(raw), size), Roi(0, 0, 2, 3), 4, 7, 0)


def test_parse_frames_checks_sequence_tag_and_roi():
    raw, _ = _frames(first=1)
    with pytest.raises(FrameError, match="out of sequence"):
        parse_frames(bytes(raw), Roi(0, 0, 2, 3), 4, 7, 0)
    raw, _ = _frames(tag=6)
    with pytest.raises(FrameError, match="burst_tag = 6"):
        parse_frames(bytes(raw), Roi(0, 0, 2, 3), 4, 7, 0)
    raw, _ = _frames()
    with pytest.raises(FrameError, match="short frame|header field"):
        parse_frames(bytes(raw), Roi(0, 0, 3, 2), 4, 7, 0)
