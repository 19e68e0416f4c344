"""The ToF camera over pyusb, speaking nlospipe's camera protocol v1 (``docs/devices.md``).

There is no public specification of the PMD CamBoard's USB protocol (the original capture
tool used the vendor's closed ``pmdsdk2``), so this module defines and implements its own
protocol for a *generic USB ToF bridge*: firmware on the camera, or a small bridge board,
that exposes the sensor's raw sub-frames this way. Every byte is documented here and in
``docs/devices.md``; :mod:`nlospipe.devices.emulators.camera` implements the device side.

Control (endpoint 0, vendor requests to the device, ``wIndex = 0``, little-endian data):

====  ================  =====  ============================================================
code  name              dir    data
====  ================  =====  ============================================================
0x01  GET_INFO          IN     64 bytes, :data:`INFO_FORMAT`
0x02  GET_STATUS        IN     16 bytes, :data:`STATUS_FORMAT`
0x10  SET_INTEGRATION   OUT    ``<I`` integration time per sub-frame, us
0x11  SET_FRAME_PERIOD  OUT    ``<I`` minimum time from one frame's start to the next, us
0x12  SET_ROI           OUT    ``<HHHH`` row0, col0, rows, cols
0x13  SET_ILLUMINATION  OUT    none; ``wValue`` 1 = illumination sync on (laser fires), 0 = off
0x20  START             OUT    ``<III`` frames, first frame index, burst tag
0x21  STOP              OUT    none; ends the burst, drops undelivered frames
====  ================  =====  ============================================================

``bmRequestType`` is 0x40 (OUT) or 0xC0 (IN). A request with a bad value stalls endpoint 0.

Frames (bulk IN endpoint ``profile.endpoint_in``): after START the camera exposes ``frames``
frames at its frame period and queues them; each bulk transfer carries whole frames only
(a transfer ends at a frame boundary). A frame is a 56-byte header (:data:`HEADER_DTYPE`)
followed by the payload: ``subframes x rows x cols`` little-endian uint16 ADC counts,
sub-frame-major then row-major. Sub-frame ``k`` holds the charge of tap A with the sensor's
reference shifted by ``k x 90`` degrees; a two-tap pixel's tap B at phase ``phi`` equals
tap A at ``phi + 180``, so the two difference images are

    d_0  = sub_0 - sub_2      (= A - B at 0 deg)
    d_90 = sub_1 - sub_3      (= A - B at 90 deg)

with tap sums ``sub_0 + sub_2`` and ``sub_1 + sub_3``. (capturetool2 forms ``sub[2+ph] -
sub[ph]`` from the vendor's raw images, whose sub-frame convention differs.)

Validation of every frame: the transfer length is a whole number of frames (else *short
frame*); magic ``b"NLTF"``, version, header size, CRC-32 of the header's first 52 bytes
(else *corrupt header*); ROI, sub-frame count and payload size as configured; burst tag and
frame index in sequence; CRC-32 of the payload. Any failure is a
:class:`~nlospipe.devices.errors.FrameError`.

Faults: a read timeout, a disconnect (``ENODEV``) or a bad frame is retried: STOP (or, after
a disconnect, re-discovery and re-configuration), then the whole burst again from its first
frame index, up to ``profile.retries`` times. The emulator draws a frame's noise from
(seed, settings, frame index) only, so a retried burst delivers the same frames.
"""

from __future__ import annotations

import errno
import struct
import time
import zlib
from dataclasses import dataclass

import numpy as np

from nlospipe.devices.errors import (
    DeviceAbsentError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceLimitError,
    DeviceTimeoutError,
    FrameError,
    TransientDeviceError,
)
from nlospipe.devices.profiles import CameraProfile

PROTOCOL_VERSION = 1
REQUEST_OUT = 0x40
REQUEST_IN = 0xC0
GET_INFO, GET_STATUS = 0x01, 0x02
SET_INTEGRATION, SET_FRAME_PERIOD, SET_ROI, SET_ILLUMINATION = 0x10, 0x11, 0x12, 0x13
FRAME_PERIOD_MAX_US = 2**32 - 1
"""The longest frame period SET_FRAME_PERIOD can carry (``<I``, us: about 71.6 minutes)."""
START, STOP = 0x20, 0x21

INFO_MAGIC = b"NLTC"
INFO_FORMAT = "<4sHHHHHHIIII16s8s8x"
"""GET_INFO: magic, protocol, width, height, subframes, adc_bits, flags (bit 0: reports temperature),
integration_min_us, integration_max_us, frame_period_min_us, max_burst_frames, serial (ASCII, NUL padded),
firmware (ASCII), 8 reserved bytes; 64 bytes."""
STATUS_FORMAT = "<hHIII"
"""GET_STATUS: temperature in 1/100 deg C (-32768: not reported), flags (bit 0 streaming, bit 1
illumination on), frames queued, frames sent since power-on, error count; 16 bytes."""
NO_TEMPERATURE = -32768

FRAME_MAGIC = b"NLTF"
HEADER_DTYPE = np.dtype([
    ("magic", "S4"), ("version", "<u2"), ("header_bytes", "<u2"),
    ("burst_tag", "<u4"), ("frame_index", "<u4"), ("timestamp_us", "<u8"),
    ("roi_row0", "<u2"), ("roi_col0", "<u2"), ("rows", "<u2"), ("cols", "<u2"),
    ("subframes", "<u2"), ("flags", "<u2"), ("integration_us", "<u4"),
    ("temperature_cdeg", "<i2"), ("reserved", "<u2"),
    ("payload_bytes", "<u4"), ("payload_crc32", "<u4"), ("header_crc32", "<u4"),
])
"""The 56-byte frame header, little-endian, packed. ``header_crc32`` is the CRC-32 (zlib) of
bytes 0-51; ``payload_crc32`` that of the payload; ``flags`` bit 0: illumination was on;
``timestamp_us``: device clock at the frame's start; ``temperature_cdeg`` as in GET_STATUS."""
HEADER_BYTES = HEADER_DTYPE.itemsize
HEADER_CRC_SPAN = HEADER_BYTES - 4
assert HEADER_BYTES == 56
FLAG_ILLUMINATION = 0x1


def frame_dtype(rows: int, cols: int, subframes: int) -> np.dtype:
    """One frame on the wire: header then payload."""
    return np.dtype([("header", HEADER_DTYPE), ("payload", "<u2", (subframes, rows, cols))])


@dataclass(frozen=True)
class CameraInfo:
    """What GET_INFO reports."""

    protocol: int
    width: int
    height: int
    subframes: int
    adc_bits: int
    reports_temperature: bool
    integration_min_us: int
    integration_max_us: int
    frame_period_min_us: int
    max_burst_frames: int
    serial: str
    firmware: str

    @property
    def full_scale(self) -> int:
        return 2**self.adc_bits - 1

    @classmethod
    def unpack(cls, data: bytes) -> "CameraInfo":
        if len(data) != struct.calcsize(INFO_FORMAT):
            raise DeviceError(f"camera GET_INFO returned {len(data)} bytes, expected {struct.calcsize(INFO_FORMAT)}")
        (magic, protocol, width, height, subframes, adc_bits, flags, int_min, int_max, period_min, max_burst,
         serial, firmware) = struct.unpack(INFO_FORMAT, data)
        if magic != INFO_MAGIC:
            raise DeviceError(f"the USB device does not speak nlospipe's camera protocol (GET_INFO magic "
                              f"{magic!r}, expected {INFO_MAGIC!r}); see docs/devices.md")
        if protocol != PROTOCOL_VERSION:
            raise DeviceError(f"camera speaks protocol version {protocol}, this nlospipe speaks {PROTOCOL_VERSION}")
        if subframes != 4:
            raise DeviceError(f"camera reports {subframes} sub-frames per frame; the 0/90 degree difference "
                              f"images need 4")
        return cls(protocol, width, height, subframes, adc_bits, bool(flags & 1), int_min, int_max, period_min,
                   max_burst, serial.rstrip(b"\0").decode("ascii", "replace"),
                   firmware.rstrip(b"\0").decode("ascii", "replace"))

    def pack(self) -> bytes:
        return struct.pack(INFO_FORMAT, INFO_MAGIC, self.protocol, self.width, self.height, self.subframes,
                           self.adc_bits, int(self.reports_temperature), self.integration_min_us,
                           self.integration_max_us, self.frame_period_min_us, self.max_burst_frames,
                           self.serial.encode("ascii")[:16], self.firmware.encode("ascii")[:8])


@dataclass(frozen=True)
class CameraStatus:
    temperature_c: float | None
    streaming: bool
    illumination: bool
    frames_queued: int
    frames_sent: int
    errors: int

    @classmethod
    def unpack(cls, data: bytes) -> "CameraStatus":
        temperature, flags, queued, sent, errors = struct.unpack(STATUS_FORMAT, data)
        return cls(None if temperature == NO_TEMPERATURE else temperature / 100.0, bool(flags & 1),
                   bool(flags & 2), queued, sent, errors)


@dataclass(frozen=True)
class Roi:
    """Region of interest: rows ``row0 .. row0 + rows``, columns ``col0 .. col0 + cols``."""

    row0: int
    col0: int
    rows: int
    cols: int


@dataclass
class FrameBatch:
    """Frames of one burst: raw sub-frames and per-frame header fields."""

    subframes: np.ndarray        # (n, subframes, rows, cols) uint16, DN
    frame_index: np.ndarray      # (n,) uint32
    timestamp_us: np.ndarray     # (n,) uint64, device clock
    temperature_c: np.ndarray    # (n,) float64, NaN where not reported
    illumination: np.ndarray     # (n,) bool

    def __len__(self) -> int:
        return len(self.subframes)


def difference_images(subframes: np.ndarray, full_scale: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 0 and 90 degree difference images of raw frames (see the module docstring).

    Parameters
    ----------
    subframes : (n, 4, rows, cols) uint16, DN

    Returns
    -------
    difference : (n, 2, rows, cols) int32, ``sub_p - sub_{p+2}`` (A - B), DN
    tap_sum : (n, 2, rows, cols) int32, ``sub_p + sub_{p+2}`` (A + B), DN
    saturated : (n, 2, rows, cols) bool, either tap at ``full_scale``
    """
    a = subframes[:, 0:2].astype(np.int32)
    b = subframes[:, 2:4].astype(np.int32)
    return a - b, a + b, (a >= full_scale) | (b >= full_scale)


def header_crc(header_bytes: bytes | memoryview) -> int:
    return zlib.crc32(header_bytes[:HEADER_CRC_SPAN])


def parse_frames(data, roi: Roi, subframes: int, burst_tag: int, first_index: int) -> np.ndarray:
    """Validate and view the frames of one bulk transfer as a structured array (see the module docstring)."""
    dtype = frame_dtype(roi.rows, roi.cols, subframes)
    view = memoryview(data).cast("B")
    if len(view) == 0 or len(view) % dtype.itemsize:
        raise FrameError(f"short frame: the camera sent {len(view)} bytes, not a whole number of "
                         f"{dtype.itemsize}-byte frames ({roi.rows} x {roi.cols} px, {subframes} sub-frames)")
    frames = np.frombuffer(view, dtype=dtype)
    headers = frames["header"]
    size = dtype.itemsize
    for i in range(len(frames)):
        start = i * size
        bad = None
        if bytes(view[start:start + 4]) != FRAME_MAGIC:
            bad = f"magic {bytes(view[start:start + 4])!r} is not {FRAME_MAGIC!r}"
        elif header_crc(view[start:start + HEADER_BYTES]) != headers["header_crc32"][i]:
            bad = "header CRC-32 mismatch"
        if bad:
            raise FrameError(f"corrupt frame header (frame {first_index + i} of burst {burst_tag}): {bad}")
    h = headers
    expect = {"version": PROTOCOL_VERSION, "header_bytes": HEADER_BYTES, "burst_tag": burst_tag,
              "roi_row0": roi.row0, "roi_col0": roi.col0, "rows": roi.rows, "cols": roi.cols,
              "subframes": subframes, "payload_bytes": size - HEADER_BYTES}
    for field, value in expect.items():
        wrong = np.flatnonzero(h[field] != value)
        if wrong.size:
            i = int(wrong[0])
            raise FrameError(f"frame {first_index + i} of burst {burst_tag}: header field {field} = "
                             f"{int(h[field][i])}, expected {value}")
    indices = first_index + np.arange(len(frames))
    if not np.array_equal(h["frame_index"], indices):
        i = int(np.flatnonzero(h["frame_index"] != indices)[0])
        raise FrameError(f"frame out of sequence in burst {burst_tag}: index {int(h['frame_index'][i])}, "
                         f"expected {int(indices[i])}")
    for i in range(len(frames)):
        start = i * size + HEADER_BYTES
        if zlib.crc32(view[start:start + size - HEADER_BYTES]) != h["payload_crc32"][i]:
            raise FrameError(f"frame {first_index + i} of burst {burst_tag}: payload CRC-32 mismatch")
    return frames


def _usb_fault(exc, action: str) -> DeviceError:
    """Map a pyusb error to a device error (transient ones are retried)."""
    import usb.core

    if isinstance(exc, usb.core.USBTimeoutError):
        return DeviceTimeoutError(f"camera: timed out {action}")
    code = getattr(exc, "errno", None)
    if code in (errno.ENODEV, errno.ENOENT, errno.ESHUTDOWN) or getattr(exc, "backend_error_code", None) == -4:
        return DeviceDisconnectedError(f"camera disconnected while {action} ({exc})")
    if code == errno.EPIPE:
        return DeviceError(f"camera rejected the request while {action} (endpoint stalled)")
    return TransientDeviceError(f"camera USB error while {action}: {exc}")


class TofCamera:
    """Driver of a camera speaking nlospipe's camera protocol v1 (see the module docstring).

    Parameters
    ----------
    profile
        USB ids, endpoint, timeouts, retries.
    backend
        A pyusb backend; ``None`` lets pyusb pick libusb (``--device sim`` passes the emulator's).
    sleep
        Waits between retries (the emulated bench passes a virtual clock).
    """

    def __init__(self, profile: CameraProfile, *, backend=None, sleep=time.sleep):
        self.profile = profile
        self._backend = backend
        self._sleep = sleep
        self._dev = None
        self.info: CameraInfo | None = None
        self._wanted: dict = {}
        self._sent: dict = {}
        self._burst_tag = 0
        self.retries_used = 0
        self.last_fault: str | None = None
        self.usb_strings: dict = {}

    # -- connection --------------------------------------------------------------------------
    @property
    def label(self) -> str:
        serial = f", serial {self.profile.serial!r}" if self.profile.serial else ""
        return f"{self.profile.vendor_id:04x}:{self.profile.product_id:04x}{serial}"

    def _discover(self):
        import usb.core

        def match(dev):
            if not self.profile.serial:
                return True
            try:
                return dev.serial_number == self.profile.serial
            except (usb.core.USBError, ValueError):
                return False

        try:
            return usb.core.find(backend=self._backend, idVendor=self.profile.vendor_id,
                                 idProduct=self.profile.product_id, custom_match=match)
        except usb.core.NoBackendError as exc:
            raise DeviceAbsentError("pyusb found no USB backend: install libusb-1.0 (e.g. apt install "
                                    "libusb-1.0-0) to drive a real camera") from exc

    def _setup(self, dev) -> None:
        import usb.core
        import usb.util

        try:
            try:
                if dev.is_kernel_driver_active(self.profile.interface):
                    dev.detach_kernel_driver(self.profile.interface)
            except (NotImplementedError, usb.core.USBError):
                pass
            dev.set_configuration()
            usb.util.claim_interface(dev, self.profile.interface)
            self._dev = dev
            self._sent = {}
            info = CameraInfo.unpack(self._control_in(GET_INFO, struct.calcsize(INFO_FORMAT), "reading GET_INFO"))
            if self.info is not None and (info.serial, info.width, info.height) != (
                    self.info.serial, self.info.width, self.info.height):
                raise DeviceError(f"a different camera answered after reconnecting (serial {info.serial!r}, "
                                  f"was {self.info.serial!r})")
            self.info = info
            self.usb_strings = {}
            for key in ("manufacturer", "product", "serial_number"):
                try:
                    self.usb_strings[key] = getattr(dev, key)
                except (usb.core.USBError, ValueError, NotImplementedError):
                    self.usb_strings[key] = None
            self._apply()
        except usb.core.USBError as exc:
            self._drop()
            raise _usb_fault(exc, "setting the camera up") from exc

    def _connect(self) -> None:
        last = None
        for attempt in range(self.profile.retries + 1):
            dev = self._discover()
            if dev is not None:
                try:
                    self._setup(dev)
                    return
                except TransientDeviceError as exc:
                    last = exc
            if attempt < self.profile.retries:
                self._sleep(self.profile.retry_delay_s)
        detail = f"; last fault: {last}" if last else ""
        raise DeviceAbsentError(
            f"no camera with USB id {self.label} ({self.profile.name}) answered after {self.profile.retries + 1} "
            f"tries{detail}. Check its cable and power, that `lsusb` lists it, and that you may access it "
            f"(udev rule); its ids are in the camera's device profile")

    def open(self) -> "TofCamera":
        """Discover the camera by vendor/product id (bounded retries), configure it and read GET_INFO."""
        self._connect()
        return self

    def _drop(self) -> None:
        if self._dev is not None:
            import usb.util

            try:
                usb.util.dispose_resources(self._dev)
            except Exception:  # a vanished device may fail to release; it is discarded either way
                pass
        self._dev = None

    def close(self) -> None:
        """Stop any burst (best effort) and release the device."""
        if self._dev is not None:
            try:
                self._control_out(STOP, 0, b"", "stopping")
            except DeviceError:
                pass
        self._drop()

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # -- control -----------------------------------------------------------------------------
    def _control_out(self, request: int, value: int, data: bytes, action: str) -> None:
        import usb.core

        try:
            self._dev.ctrl_transfer(REQUEST_OUT, request, value, 0, data or None,
                                    timeout=self.profile.control_timeout_ms)
        except usb.core.USBError as exc:
            raise _usb_fault(exc, action) from exc

    def _control_in(self, request: int, length: int, action: str) -> bytes:
        import usb.core

        try:
            data = bytes(self._dev.ctrl_transfer(REQUEST_IN, request, 0, 0, length,
                                                 timeout=self.profile.control_timeout_ms))
        except usb.core.USBError as exc:
            raise _usb_fault(exc, action) from exc
        if len(data) != length:
            raise FrameError(f"camera answered {action} with {len(data)} bytes, expected {length}")
        return data

    def configure(self, *, integration_us: int | None = None, frame_period_us: int | None = None,
                  roi: Roi | None = None, illumination: bool | None = None) -> None:
        """Set acquisition parameters (only changed ones are sent; all are re-sent after a reconnect)."""
        info = self.info
        if integration_us is not None and not info.integration_min_us <= integration_us <= info.integration_max_us:
            raise DeviceLimitError(f"integration time {integration_us} us is outside the camera's "
                                   f"{info.integration_min_us}-{info.integration_max_us} us")
        if frame_period_us is not None and frame_period_us < info.frame_period_min_us:
            raise DeviceLimitError(f"frame period {frame_period_us} us is below the camera's minimum "
                                   f"{info.frame_period_min_us} us")
        if roi is not None and not (0 <= roi.row0 and 0 <= roi.col0 and roi.rows >= 1 and roi.cols >= 1
                                    and roi.row0 + roi.rows <= info.height and roi.col0 + roi.cols <= info.width):
            raise DeviceLimitError(f"region of interest {roi} does not fit the {info.width} x {info.height} sensor")
        for key, value in (("integration_us", integration_us), ("frame_period_us", frame_period_us),
                           ("roi", roi), ("illumination", illumination)):
            if value is not None:
                self._wanted[key] = value
        self._with_retries(self._apply, "configuring the camera")

    def _apply(self) -> None:
        wanted = dict(self._wanted)
        wanted.setdefault("roi", Roi(0, 0, self.info.height, self.info.width))
        for key, value in wanted.items():
            if self._sent.get(key) == value:
                continue
            if key == "integration_us":
                self._control_out(SET_INTEGRATION, 0, struct.pack("<I", value), f"setting integration {value} us")
            elif key == "frame_period_us":
                self._control_out(SET_FRAME_PERIOD, 0, struct.pack("<I", value), f"setting frame period {value} us")
            elif key == "roi":
                self._control_out(SET_ROI, 0, struct.pack("<HHHH", value.row0, value.col0, value.rows, value.cols),
                                  "setting the region of interest")
            elif key == "illumination":
                self._control_out(SET_ILLUMINATION, int(bool(value)), b"", "switching the illumination sync")
            self._sent[key] = value

    @property
    def roi(self) -> Roi:
        return self._wanted.get("roi") or Roi(0, 0, self.info.height, self.info.width)

    def status(self) -> CameraStatus:
        return self._with_retries(
            lambda: CameraStatus.unpack(self._control_in(GET_STATUS, struct.calcsize(STATUS_FORMAT),
                                                         "reading GET_STATUS")), "reading the status")

    # -- frames ------------------------------------------------------------------------------
    def _with_retries(self, action, what: str):
        last = None
        for attempt in range(self.profile.retries + 1):
            try:
                if self._dev is None:
                    self._connect()
                return action()
            except TransientDeviceError as exc:
                last = exc
                self.retries_used += 1
                self.last_fault = str(exc)
                self._recover(exc)
                if attempt < self.profile.retries:
                    self._sleep(self.profile.retry_delay_s)
            except DeviceAbsentError as exc:
                last = exc
                self.retries_used += 1
                self.last_fault = str(exc)
                break
        raise DeviceError(f"camera {self.label}: {what} failed after {self.profile.retries + 1} tries; "
                          f"last fault: {last}")

    def _recover(self, exc: Exception) -> None:
        if isinstance(exc, DeviceDisconnectedError):
            self._drop()
            return
        if self._dev is not None:
            try:
                self._control_out(STOP, 0, b"", "stopping after a fault")
            except DeviceError:
                self._drop()

    def acquire(self, frames: int, first_index: int = 0) -> FrameBatch:
        """Expose and read ``frames`` frames numbered from ``first_index`` (bursts split as the camera allows).

        A transient fault re-acquires the whole request from ``first_index`` (bounded retries).
        """
        if frames < 1:
            raise ValueError("frames must be at least 1")
        return self._with_retries(lambda: self._acquire_once(frames, first_index), f"reading {frames} frames")

    def _acquire_once(self, frames: int, first_index: int) -> FrameBatch:
        import usb.core

        roi = self.roi
        info = self.info
        period_us = self._sent.get("frame_period_us", info.frame_period_min_us)
        out = np.empty((frames, info.subframes, roi.rows, roi.cols), np.uint16)
        index = np.empty(frames, np.uint32)
        stamp = np.empty(frames, np.uint64)
        temperature = np.empty(frames, np.float64)
        lit = np.empty(frames, bool)
        frame_bytes = frame_dtype(roi.rows, roi.cols, info.subframes).itemsize
        done = 0
        while done < frames:
            burst = min(frames - done, info.max_burst_frames)
            self._burst_tag = (self._burst_tag + 1) & 0xFFFFFFFF
            tag = self._burst_tag
            self._control_out(START, 0, struct.pack("<III", burst, first_index + done, tag), "starting a burst")
            got = 0
            while got < burst:
                want = min(burst - got, self.profile.frames_per_transfer)
                timeout = int(self.profile.frame_timeout_ms + want * period_us / 1000 + 1)
                try:
                    data = self._dev.read(self.profile.endpoint_in, want * frame_bytes, timeout=timeout)
                except usb.core.USBError as exc:
                    raise _usb_fault(exc, f"reading frames of burst {tag}") from exc
                parsed = parse_frames(data, roi, info.subframes, tag, first_index + done + got)
                n = len(parsed)
                if n > want:
                    raise FrameError(f"the camera sent {n} frames where {want} were asked for")
                sl = slice(done + got, done + got + n)
                out[sl] = parsed["payload"]
                header = parsed["header"]
                index[sl] = header["frame_index"]
                stamp[sl] = header["timestamp_us"]
                t = header["temperature_cdeg"].astype(np.float64)
                temperature[sl] = np.where(t == NO_TEMPERATURE, np.nan, t / 100.0)
                lit[sl] = (header["flags"] & FLAG_ILLUMINATION) != 0
                got += n
            done += burst
        return FrameBatch(out, index, stamp, temperature, lit)

    def identity(self) -> dict:
        """What the metadata records about the camera."""
        info = self.info
        return {"name": self.profile.name, "usb_id": f"{self.profile.vendor_id:04x}:{self.profile.product_id:04x}",
                "serial": info.serial if info else None, "firmware": info.firmware if info else None,
                "protocol": info.protocol if info else None, "usb_strings": dict(self.usb_strings),
                "sensor_px": [info.width, info.height] if info else None,
                "adc_bits": info.adc_bits if info else None}
