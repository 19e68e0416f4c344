"""An emulated modulation unit, reached by pyserial as ``nlosmod://<name>``.

It parses the unit's write-only ASCII protocol (``Q``, ``F %X``, ``P %hX``, ``S %hX``, each
ending in ``\\n``), tracks the state the emulated camera reads (tuning word, phase word,
shutter), keeps a log of every command, and injects ``serial-absent`` and ``serial-timeout``
faults (:mod:`nlospipe.devices.emulators.faults`). Like the real unit it never answers and
silently ignores a line it cannot parse (the emulator records it in :attr:`errors`). A port
opened with anything other than 57600 baud 8N1 receives garbage: every line is an error.
"""

from __future__ import annotations

import itertools
import threading

from nlospipe.devices.emulators.faults import Fault

PROTOCOL = "nlosmod"
_UNITS: dict[str, "ModulationUnitEmulator"] = {}
_LOCK = threading.Lock()
_NAMES = itertools.count(1)


class ModulationUnitEmulator:
    """State and command parser of the emulated unit."""

    def __init__(self, clock_mhz: float = 600.0, idle_frequency_mhz: float = 31.0, faults: tuple[Fault, ...] = ()):
        self.clock_mhz = clock_mhz
        self.tuning_word = round(2**32 * idle_frequency_mhz / clock_mhz)
        self.phase_word = 0
        self.shutter_us = 1920
        self.quiet = False
        self.faults = tuple(f for f in faults if f.kind in ("serial-absent", "serial-timeout"))
        self.commands: list[str] = []
        self.errors: list[str] = []
        self.opens = 0
        self.writes = 0
        self._buffer = b""
        self.name: str | None = None

    # -- port side ---------------------------------------------------------------------------
    def connect(self) -> None:
        """A port is being opened (raises like a missing device for ``serial-absent``)."""
        from serial import SerialException

        attempt = self.opens
        self.opens += 1
        for fault in self.faults:
            if fault.kind == "serial-absent" and fault.covers(attempt):
                raise SerialException(f"[Errno 2] could not open port {PROTOCOL}://{self.name}: "
                                      f"No such file or directory (emulated: serial-absent)")
        self._buffer = b""  # a re-opened port starts a fresh line

    def receive(self, data: bytes, framing_ok: bool = True) -> None:
        """Bytes written to the port (raises ``SerialTimeoutException`` for ``serial-timeout``)."""
        from serial import SerialTimeoutException

        number = self.writes
        self.writes += 1
        for fault in self.faults:
            if fault.kind == "serial-timeout" and fault.covers(number):
                raise SerialTimeoutException(f"Write timeout (emulated: serial-timeout, write {number})")
        self._buffer += bytes(data)
        *lines, self._buffer = self._buffer.split(b"\n")
        for line in lines:
            self._command(line, framing_ok)

    def _command(self, raw: bytes, framing_ok: bool) -> None:
        if not framing_ok:
            self.errors.append(f"garbled line (wrong baud rate or framing): {raw!r}")
            return
        text = raw.decode("ascii", "replace").strip()
        if not text:
            return
        self.commands.append(text)
        op, _, arg = text.partition(" ")
        try:
            if op == "Q" and not arg:
                self.quiet = True
            elif op == "F" and arg and len(arg) <= 8 and arg == arg.upper():
                self.tuning_word = int(arg, 16)
            elif op == "P" and arg and len(arg) <= 4 and arg == arg.upper():
                value = int(arg, 16)
                if value > 0x3FFF:
                    raise ValueError("phase word above 14 bits")
                self.phase_word = value
            elif op == "S" and arg and len(arg) <= 4 and arg == arg.upper():
                self.shutter_us = int(arg, 16)
            else:
                raise ValueError("unknown command")
        except ValueError as exc:
            self.errors.append(f"{text!r}: {exc}")

    # -- what the camera sees ----------------------------------------------------------------
    @property
    def frequency_mhz(self) -> float:
        return self.tuning_word * self.clock_mhz / 2**32


def register(unit: ModulationUnitEmulator) -> str:
    """Make ``unit`` reachable as ``nlosmod://<name>``; returns the URL."""
    import serial

    if "nlospipe.devices.emulators" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("nlospipe.devices.emulators")
    with _LOCK:
        name = f"unit{next(_NAMES)}"
        _UNITS[name] = unit
    unit.name = name
    return f"{PROTOCOL}://{name}"


def unregister(unit: ModulationUnitEmulator) -> None:
    with _LOCK:
        _UNITS.pop(unit.name, None)


def lookup(name: str) -> ModulationUnitEmulator | None:
    with _LOCK:
        return _UNITS.get(name)
