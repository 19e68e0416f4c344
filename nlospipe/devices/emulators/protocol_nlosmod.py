"""pyserial URL handler ``nlosmod://<name>``: a serial port wired to an emulated modulation unit.

pyserial finds this module because :func:`nlospipe.devices.emulators.modulation.register`
adds ``nlospipe.devices.emulators`` to ``serial.protocol_handler_packages``; then
``serial.serial_for_url("nlosmod://unit1", baudrate=57600)`` returns a :class:`Serial`.
"""

from __future__ import annotations

import urllib.parse

from serial.serialutil import EIGHTBITS, PARITY_NONE, STOPBITS_ONE, PortNotOpenError, SerialBase, SerialException

from nlospipe.devices.emulators.modulation import PROTOCOL, lookup

UNIT_BAUD = 57600


class Serial(SerialBase):
    """The port side of an emulated unit (write-only, like the real one)."""

    def open(self):
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        parts = urllib.parse.urlsplit(self._port)
        if parts.scheme != PROTOCOL or not parts.netloc:
            raise SerialException(f"expected {PROTOCOL}://<name>, got {self._port!r}")
        unit = lookup(parts.netloc)
        if unit is None:
            raise SerialException(f"[Errno 2] could not open port {self._port}: No such file or directory "
                                  f"(no emulated unit named {parts.netloc!r})")
        unit.connect()
        self._unit = unit
        self.is_open = True

    def _reconfigure_port(self, *args, **kwargs):
        pass

    def close(self):
        self.is_open = False
        self._unit = None

    def _framing_ok(self) -> bool:
        return (self._baudrate == UNIT_BAUD and self._bytesize == EIGHTBITS and self._parity == PARITY_NONE
                and self._stopbits == STOPBITS_ONE)

    @property
    def in_waiting(self):
        if not self.is_open:
            raise PortNotOpenError()
        return 0

    def read(self, size=1):
        if not self.is_open:
            raise PortNotOpenError()
        return b""  # the unit never answers

    def write(self, data):
        if not self.is_open:
            raise PortNotOpenError()
        data = bytes(data)
        self._unit.receive(data, self._framing_ok())
        return len(data)

    def flush(self):
        if not self.is_open:
            raise PortNotOpenError()

    def reset_input_buffer(self):
        pass

    def reset_output_buffer(self):
        pass
