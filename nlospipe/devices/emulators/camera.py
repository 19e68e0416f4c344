"""An emulated ToF camera behind a pyusb backend, speaking nlospipe's camera protocol v1.

:class:`EmulatedCamera` is the device: descriptors (ids from the camera profile, so
discovery goes through ``usb.core.find`` exactly as for hardware), string descriptors, the
vendor control requests and the bulk frame stream of :mod:`nlospipe.devices.camera`.
:class:`EmulatedUsbBackend` is the ``usb.backend.IBackend`` that pyusb calls.

Frames: the light of each sub-frame comes from a source (:mod:`.sources`) for the emulated
modulation unit's *current* tuning word, phase word and shutter and the camera's
illumination sync; each tap is read out like the simulator's (``nlospipe.simulator.noise``):
``Poisson(mean) + Normal(0, read noise)`` electrons, ``round(e / gain)`` DN, clipped to the
ADC range. Invalid border pixels (the rig's ``invalid_*``) carry junk (sub-frames 0 and 1 at
full scale, 2 and 3 at 0) that the host must mask.

Noise depends only on what was asked for: frames are drawn in blocks of :data:`BLOCK`
consecutive frame indices, block ``b`` from ``numpy.random.default_rng([seed, 0x4E4C,
tuning word, phase word, shutter, integration time, illumination, roi..., b])``. So a frame's
values depend on the seed, the settings and its frame index only -- never on retries,
earlier bursts or how the host splits its reads -- and a resumed capture sees the same
frames as an uninterrupted one.

Time is virtual: frames are produced as fast as numpy allows, the device clock in their
timestamps advances by the frame period. The emulator counts frames whose duty cycle
(``subframes x shutter / frame period`` with the laser on) is not below 4 % in
:attr:`EmulatedCamera.duty_violations`.
"""

from __future__ import annotations

import errno
import math
import struct
from types import SimpleNamespace

import numpy as np
import usb.backend

from nlospipe.devices import camera as proto
from nlospipe.devices.emulators.faults import Fault

BLOCK = 16
"""Frames drawn together from one random generator."""

_PAYLOAD_CRC = proto.HEADER_DTYPE.fields["payload_crc32"][1]
_HEADER_CRC = proto.HEADER_DTYPE.fields["header_crc32"][1]

USB_STRINGS = {1: "nlospipe", 2: "emulated ToF camera (protocol v1)"}
DUTY_LIMIT = 0.04


def _usb_error(message: str, code: int, libusb_code: int):
    import usb.core

    return usb.core.USBError(message, libusb_code, code)


def _no_device():
    return _usb_error("No such device (it may have been disconnected)", errno.ENODEV, -4)


def _stall():
    return _usb_error("Pipe error", errno.EPIPE, -9)


def _timeout():
    import usb.core

    return usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)


class EmulatedCamera:
    """The device side of the protocol (see the module docstring)."""

    def __init__(self, profile, rig, source, unit, *, seed: int = 0, faults: tuple[Fault, ...] = (),
                 serial: str = "NLSIM0001", frame_period_min_us: int = 11_111, max_burst_frames: int = 1024,
                 integration_range_us: tuple[int, int] = (1, 20_000)):
        from nlospipe.forward.taps import TapModel
        from nlospipe.rig.geometry import valid_pixel_mask

        cam = rig.settings.camera
        self.profile = profile
        self.source = source
        self.unit = unit
        self.seed = int(seed)
        self.taps = TapModel.from_sensor(rig.settings.sensor)
        self.info = proto.CameraInfo(proto.PROTOCOL_VERSION, cam.width_px, cam.height_px, 4,
                                     rig.settings.sensor.adc_bits, True, integration_range_us[0],
                                     integration_range_us[1], frame_period_min_us, max_burst_frames, serial, "emu-1.0")
        self.border = ~valid_pixel_mask(rig)
        self.faults = tuple(f for f in faults if f.kind.startswith("usb-") or f.kind in (
            "short-frame", "corrupt-header", "outlier-frame"))
        self.present = True
        self.absent_for: int | None = 0
        self.generation = 0
        self.discoveries = 0
        self.frames_generated = 0
        self.frames_sent = 0
        self.transfers = 0
        self.device_clock_us = 0
        self.duty_violations = 0
        self.log: list[str] = []
        self._power_on()

    # -- state ----------------------------------------------------------------------------------
    def _power_on(self) -> None:
        info = self.info
        self.present = True
        self.configuration = 0
        self.integration_us = 1000
        self.frame_period_us = info.frame_period_min_us
        self.roi = proto.Roi(0, 0, info.height, info.width)
        self.illumination = True
        self.burst = None
        self._block_key = None
        self._block = None

    def enumerate(self) -> bool:
        """Whether a discovery lists the camera now (usb-absent, and the aftermath of usb-disconnect)."""
        n = self.discoveries
        self.discoveries += 1
        if any(f.kind == "usb-absent" and f.covers(n) for f in self.faults):
            return False
        if not self.present:
            if self.absent_for is None:
                return False
            if self.absent_for > 0:
                self.absent_for -= 1
                return False
            self.generation += 1
            self._power_on()
            self.log.append(f"re-enumerated (generation {self.generation})")
        return True

    def check(self, handle) -> None:
        if not self.present or handle.generation != self.generation:
            raise _no_device()

    def temperature_cdeg(self) -> int:
        return int(round(100 * (30.0 + 5.0 * (1.0 - math.exp(-self.frames_sent / 20_000.0)))))

    # -- control --------------------------------------------------------------------------------
    def control_in(self, request: int, value: int, index: int, length: int) -> bytes:
        if request == 6 and value >> 8 == 3:  # standard GET_DESCRIPTOR (string)
            number = value & 0xFF
            if number == 0:
                body = struct.pack("<H", 0x0409)
            else:
                text = USB_STRINGS.get(number) if number != 3 else self.info.serial
                if text is None:
                    raise _stall()
                body = text.encode("utf-16-le")
            return (bytes([2 + len(body), 3]) + body)[:length]
        if request == proto.GET_INFO:
            return self.info.pack()[:length]
        if request == proto.GET_STATUS:
            flags = (1 if self.burst else 0) | (2 if self.illumination else 0)
            queued = self.burst["n"] - self.burst["next"] if self.burst else 0
            return struct.pack(proto.STATUS_FORMAT, self.temperature_cdeg(), flags, queued, self.frames_sent,
                               self.duty_violations)[:length]
        raise _stall()

    def control_out(self, request: int, value: int, data: bytes) -> None:
        info = self.info
        try:
            if request == proto.SET_INTEGRATION:
                (us,) = struct.unpack("<I", data)
                if not info.integration_min_us <= us <= info.integration_max_us:
                    raise ValueError
                self.integration_us = us
            elif request == proto.SET_FRAME_PERIOD:
                (us,) = struct.unpack("<I", data)
                if us < info.frame_period_min_us:
                    raise ValueError
                self.frame_period_us = us
            elif request == proto.SET_ROI:
                roi = proto.Roi(*struct.unpack("<HHHH", data))
                if (roi.rows < 1 or roi.cols < 1 or roi.row0 + roi.rows > info.height
                        or roi.col0 + roi.cols > info.width):
                    raise ValueError
                self.roi = roi
            elif request == proto.SET_ILLUMINATION:
                if data or value not in (0, 1):
                    raise ValueError
                self.illumination = bool(value)
            elif request == proto.START:
                n, first, tag = struct.unpack("<III", data)
                if not 1 <= n <= info.max_burst_frames:
                    raise ValueError
                self.burst = {"n": n, "first": first, "tag": tag, "next": 0}
            elif request == proto.STOP:
                if data:
                    raise ValueError
                self.burst = None
            else:
                raise ValueError
        except (ValueError, struct.error):
            self.log.append(f"stalled request {request:#04x} (value {value}, {len(data)} bytes)")
            raise _stall() from None

    # -- frames ---------------------------------------------------------------------------------
    def _settings_key(self) -> tuple:
        u = self.unit
        return (u.tuning_word, u.phase_word, u.shutter_us, self.integration_us, int(self.illumination))

    def _means(self, key) -> np.ndarray:
        from nlospipe.devices.modulation import phase_word_delay_ns

        tuning, phase, shutter, _, lit = key
        frequency = tuning * self.unit.clock_mhz / 2**32
        delay = phase_word_delay_ns(phase, frequency)
        cache = getattr(self, "_mean_cache", None)
        if cache is None or cache[0] != key:
            self._mean_cache = (key, self.source.means(frequency, delay, shutter, bool(lit)))
        return self._mean_cache[1]

    def _draw_block(self, key, block: int) -> np.ndarray:
        roi = self.roi
        full_key = key + (roi.row0, roi.col0, roi.rows, roi.cols, block)
        if self._block_key == full_key:
            return self._block
        means = self._means(key)[:, roi.row0:roi.row0 + roi.rows, roi.col0:roi.col0 + roi.cols]
        rng = np.random.default_rng([self.seed, 0x4E4C, *full_key])
        lam = np.broadcast_to(means, (BLOCK,) + means.shape)
        electrons = rng.poisson(lam) + rng.normal(0.0, self.taps.read_noise_e, lam.shape)
        dn = np.clip(np.rint(electrons / self.taps.gain_e_per_dn), 0, self.taps.full_scale_dn).astype(np.uint16)
        border = self.border[roi.row0:roi.row0 + roi.rows, roi.col0:roi.col0 + roi.cols]
        dn[:, 0:2, border] = self.taps.full_scale_dn
        dn[:, 2:4, border] = 0
        self._block_key, self._block = full_key, dn
        return dn

    def _frames(self, indices: np.ndarray) -> np.ndarray:
        roi = self.roi
        key = self._settings_key()
        dtype = proto.frame_dtype(roi.rows, roi.cols, 4)
        frames = np.zeros(len(indices), dtype)
        blocks = indices // BLOCK
        for block in np.unique(blocks):
            here = blocks == block
            frames["payload"][here] = self._draw_block(key, int(block))[indices[here] % BLOCK]
        h = frames["header"]
        h["magic"] = proto.FRAME_MAGIC
        h["version"] = proto.PROTOCOL_VERSION
        h["header_bytes"] = proto.HEADER_BYTES
        h["burst_tag"] = self.burst["tag"]
        h["frame_index"] = indices
        h["timestamp_us"] = self.device_clock_us + self.frame_period_us * np.arange(len(indices), dtype=np.uint64)
        h["roi_row0"], h["roi_col0"], h["rows"], h["cols"] = roi.row0, roi.col0, roi.rows, roi.cols
        h["subframes"] = 4
        h["flags"] = proto.FLAG_ILLUMINATION if self.illumination else 0
        h["integration_us"] = self.integration_us
        h["temperature_cdeg"] = self.temperature_cdeg()
        h["payload_bytes"] = dtype.itemsize - proto.HEADER_BYTES
        return frames

    def _seal(self, frames: np.ndarray) -> bytes:
        raw = bytearray(frames.tobytes())
        size = frames.dtype.itemsize
        for i in range(len(frames)):
            start = i * size
            payload_crc = _crc(raw[start + proto.HEADER_BYTES:start + size])
            raw[start + _PAYLOAD_CRC:start + _PAYLOAD_CRC + 4] = struct.pack("<I", payload_crc)
            raw[start + _HEADER_CRC:start + _HEADER_CRC + 4] = struct.pack(
                "<I", _crc(raw[start:start + proto.HEADER_CRC_SPAN]))
        return bytes(raw)

    def read(self, handle, size: int) -> bytes:
        """One bulk IN transfer of at most ``size`` bytes: whole frames of the current burst."""
        self.check(handle)
        burst = self.burst
        if burst is None or burst["next"] >= burst["n"]:
            raise _timeout()
        dtype = proto.frame_dtype(self.roi.rows, self.roi.cols, 4)
        count = min(size // dtype.itemsize, burst["n"] - burst["next"])
        if count < 1:
            raise _usb_error("Overflow", errno.EOVERFLOW, -8)
        first_global = self.frames_generated
        hits = {}
        for k in range(count):
            for fault in self.faults:
                if fault.kind != "usb-absent" and fault.covers(first_global + k):
                    hits.setdefault(k, fault)
        cut = min(hits, default=None)
        fault = hits.get(cut)
        if fault is not None and fault.kind in ("usb-disconnect", "usb-timeout"):
            self.frames_generated += cut + 1
            self.burst = None
            if fault.kind == "usb-timeout":
                self.log.append(f"fault {fault}: read timed out at frame {first_global + cut}")
                raise _timeout()
            self.present = False
            self.absent_for = fault.count
            self.log.append(f"fault {fault}: disconnected at frame {first_global + cut}")
            raise _no_device()
        indices = burst["first"] + burst["next"] + np.arange(count, dtype=np.uint32)
        frames = self._frames(indices)
        for k, hit in hits.items():
            if hit.kind == "outlier-frame":
                sub = frames["payload"][k, 0].astype(np.int32) + 400
                frames["payload"][k, 0] = np.minimum(sub, self.taps.full_scale_dn).astype(np.uint16)
        raw = self._seal(frames)
        size_frame = dtype.itemsize
        for k, hit in hits.items():
            if hit.kind == "corrupt-header":
                start = k * size_frame
                raw = raw[:start] + b"X" + raw[start + 1:]
        self.frames_generated += count
        if self.illumination and 4 * self.unit.shutter_us / self.frame_period_us >= DUTY_LIMIT:
            self.duty_violations += count
        if fault is not None and fault.kind == "short-frame":
            self.log.append(f"fault {fault}: short transfer at frame {first_global + cut}")
            self.burst = None
            return raw[:cut * size_frame + size_frame // 2]
        burst["next"] += count
        self.frames_sent += count
        self.transfers += 1
        self.device_clock_us += count * self.frame_period_us
        if burst["next"] >= burst["n"]:
            self.burst = None
        return raw


def _crc(data) -> int:
    import zlib

    return zlib.crc32(data)


def _descriptor(**fields):
    return SimpleNamespace(extra_descriptors=[], **fields)


class _Handle:
    def __init__(self, generation: int):
        self.generation = generation


class EmulatedUsbBackend(usb.backend.IBackend):
    """A pyusb backend with one emulated camera on it."""

    def __init__(self, camera: EmulatedCamera):
        self.camera = camera

    # enumeration and descriptors
    def enumerate_devices(self):
        if self.camera.enumerate():
            yield self.camera

    def get_parent(self, dev):
        return None

    def get_device_descriptor(self, dev):
        p = self.camera.profile
        return _descriptor(bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
                           bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=p.vendor_id, idProduct=p.product_id,
                           bcdDevice=0x0100, iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1,
                           address=7, bus=1, port_number=1, port_numbers=(1,), speed=3)

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError("the emulated camera has one configuration")
        return _descriptor(bLength=9, bDescriptorType=2, wTotalLength=25, bNumInterfaces=1, bConfigurationValue=1,
                           iConfiguration=0, bmAttributes=0x80, bMaxPower=250)

    def get_interface_descriptor(self, dev, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError("the emulated camera has one interface")
        return _descriptor(bLength=9, bDescriptorType=4, bInterfaceNumber=self.camera.profile.interface,
                           bAlternateSetting=0, bNumEndpoints=1, bInterfaceClass=0xFF, bInterfaceSubClass=0,
                           bInterfaceProtocol=0, iInterface=0)

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        if ep != 0:
            raise IndexError("the emulated camera has one endpoint")
        return _descriptor(bLength=7, bDescriptorType=5, bEndpointAddress=self.camera.profile.endpoint_in,
                           bmAttributes=0x02, wMaxPacketSize=512, bInterval=0, bRefresh=0, bSynchAddress=0)

    # handles
    def open_device(self, dev):
        if not self.camera.present:
            raise _no_device()
        return _Handle(self.camera.generation)

    def close_device(self, dev_handle):
        pass

    def set_configuration(self, dev_handle, config_value):
        self.camera.check(dev_handle)
        self.camera.configuration = config_value

    def get_configuration(self, dev_handle):
        self.camera.check(dev_handle)
        return self.camera.configuration

    def set_interface_altsetting(self, dev_handle, intf, altsetting):
        self.camera.check(dev_handle)

    def claim_interface(self, dev_handle, intf):
        self.camera.check(dev_handle)

    def release_interface(self, dev_handle, intf):
        self.camera.check(dev_handle)

    def clear_halt(self, dev_handle, ep):
        self.camera.check(dev_handle)

    def reset_device(self, dev_handle):
        self.camera.check(dev_handle)
        self.camera._power_on()

    def is_kernel_driver_active(self, dev_handle, intf):
        return False

    def detach_kernel_driver(self, dev_handle, intf):
        pass

    def attach_kernel_driver(self, dev_handle, intf):
        pass

    # transfers
    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        if ep != self.camera.profile.endpoint_in:
            raise _stall()
        data = self.camera.read(dev_handle, len(buff) * buff.itemsize)
        memoryview(buff).cast("B")[:len(data)] = data
        return len(data)

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        raise _stall()

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        self.camera.check(dev_handle)
        if bmRequestType & 0x80:
            reply = self.camera.control_in(bRequest, wValue, wIndex, len(data) * data.itemsize)
            memoryview(data).cast("B")[:len(reply)] = reply
            return len(reply)
        payload = bytes(data) if data is not None else b""
        self.camera.control_out(bRequest, wValue, payload)
        return len(payload)
