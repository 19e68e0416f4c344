"""The modulation source: the rig's USB-serial modulation control unit, over pyserial.

Protocol (``../shared/REFERENCE.md``; the original capture tool's ``SerialPort.cpp`` and
``capturetool2.cpp``): 57600 baud, 8 data bits, no parity, 1 stop bit; write-only ASCII lines.

``Q\\n``       quiet mode (sent once after opening)
``F %X\\n``    frequency tuning word ``w = round(2^32 f / f_clock)``, uppercase hex, 32 bit;
              the unit then runs at ``f_true = w f_clock / 2^32`` (``f_clock`` = 600 MHz)
``P %hX\\n``   phase word ``p = round(f_true * delay * 16384) & 0x3FFF``, 14 bit: delays the
              light source by ``p / 16384`` of a modulation period (modulo one period)
``S %hX\\n``   laser shutter in microseconds, uppercase hex

The unit idles at 31 MHz; like the original tool, the driver sets the idle frequency
between bursts and on close. Every value is checked against the device profile's limits
before anything is sent: frequency 1-180 MHz, shutter 3-1920 us, and a duty cycle (laser
on-time over frame period: ``subframes x shutter / frame period``) strictly below 4 %.

A write that does not complete within ``write_timeout_s`` (pyserial's
``SerialTimeoutException``) or fails (``SerialException``) is a transient fault: the driver
closes the port, waits, re-opens it, terminates any half-sent line, re-sends ``Q`` and the
unit's whole state (F, P, S) and then the command, up to ``retries`` times; then it raises a
:class:`~nlospipe.devices.errors.DeviceTimeoutError` that says what failed and what to check.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from nlospipe.devices.errors import DeviceAbsentError, DeviceLimitError, DeviceTimeoutError
from nlospipe.devices.profiles import ModulationProfile

PHASE_MASK = 0x3FFF
PHASE_STEPS = 16384
"""The phase word counts 1/16384 of a modulation period (14 bits)."""

QUIET = b"Q\n"


def tuning_word(frequency_mhz: float, clock_mhz: float) -> int:
    """32-bit tuning word ``round(2^32 f / f_clock)`` (rounding half up, as the original tool)."""
    word = math.floor(2**32 * frequency_mhz / clock_mhz + 0.5)
    if not 0 < word < 2**32:
        raise DeviceLimitError(f"{frequency_mhz:g} MHz cannot be set with a {clock_mhz:g} MHz synthesiser clock")
    return word


def tuned_frequency_mhz(word: int, clock_mhz: float) -> float:
    """The frequency the unit runs at for a tuning word: ``w f_clock / 2^32``."""
    return word * clock_mhz / 2**32


def phase_word(frequency_mhz: float, delay_ns: float) -> int:
    """14-bit phase word for a source delay: ``round(f * delay * 16384) & 0x3FFF``.

    ``frequency_mhz * delay_ns * 1e-3`` is the delay in modulation periods; negative delays and
    delays beyond one period wrap (the phase shifter is periodic).
    """
    return math.floor(frequency_mhz * delay_ns * 1e-3 * PHASE_STEPS + 0.5) & PHASE_MASK


def phase_word_delay_ns(word: int, frequency_mhz: float) -> float:
    """The delay a phase word realises, in ``[0, 1/f)`` ns."""
    return (word & PHASE_MASK) / PHASE_STEPS * 1e3 / frequency_mhz


def encode_frequency(word: int) -> bytes:
    return f"F {word:X}\n".encode("ascii")


def encode_phase(word: int) -> bytes:
    if not 0 <= word <= PHASE_MASK:
        raise ValueError(f"phase word {word} is not 14 bit")
    return f"P {word:X}\n".encode("ascii")


def encode_shutter(shutter_us: int) -> bytes:
    if not 0 <= shutter_us <= 0xFFFF:
        raise ValueError(f"shutter {shutter_us} us does not fit 16 bits")
    return f"S {shutter_us:X}\n".encode("ascii")


def duty_cycle(shutter_us: float, frame_period_us: float, subframes: int) -> float:
    """Laser on-time fraction: each frame fires ``subframes`` exposures of ``shutter_us``."""
    return subframes * shutter_us / frame_period_us


def frame_period_for_duty(shutter_us: float, subframes: int, duty: float) -> int:
    """The shortest whole-microsecond frame period that keeps the duty cycle at or below ``duty``."""
    return math.ceil(subframes * shutter_us / duty)


def check_frequency(profile: ModulationProfile, frequency_mhz: float) -> None:
    if not profile.frequency_min_mhz <= frequency_mhz <= profile.frequency_max_mhz:
        raise DeviceLimitError(f"modulation frequency {frequency_mhz:g} MHz is outside the limits of "
                               f"{profile.name} ({profile.frequency_min_mhz:g}-{profile.frequency_max_mhz:g} MHz)")


def check_shutter(profile: ModulationProfile, shutter_us: int) -> None:
    if int(shutter_us) != shutter_us or not profile.shutter_min_us <= shutter_us <= profile.shutter_max_us:
        raise DeviceLimitError(f"shutter {shutter_us} us is outside the limits of {profile.name} "
                               f"({profile.shutter_min_us}-{profile.shutter_max_us} us, whole microseconds)")


def check_duty_cycle(profile: ModulationProfile, shutter_us: float, frame_period_us: float, subframes: int) -> None:
    duty = duty_cycle(shutter_us, frame_period_us, subframes)
    if not duty < profile.duty_cycle_max:
        raise DeviceLimitError(
            f"duty cycle {100 * duty:.2f} % ({subframes} x {shutter_us} us laser on per {frame_period_us} us frame) "
            f"is not below the {100 * profile.duty_cycle_max:g} % limit of {profile.name}; use a longer frame "
            f"period or a shorter shutter")


@dataclass
class UnitState:
    """What the driver last sent (None: not sent since opening)."""

    tuning_word: int | None = None
    phase_word: int | None = None
    shutter_us: int | None = None


class ModulationUnit:
    """Driver of the modulation control unit (see the module docstring).

    Parameters
    ----------
    profile
        Port, baud rate, clock and limits.
    port
        Overrides ``profile.port`` (``--device sim`` passes an emulator URL ``nlosmod://...``).
    sleep
        Waits between retries (the emulated bench passes a virtual clock).
    """

    def __init__(self, profile: ModulationProfile, *, port: str | None = None, sleep=time.sleep):
        self.profile = profile
        self.port = port or profile.port
        self._sleep = sleep
        self._serial = None
        self.state = UnitState()
        self.retries_used = 0
        self.last_fault: str | None = None

    # -- connection --------------------------------------------------------------------------
    def _open_port(self):
        import serial

        return serial.serial_for_url(self.port, baudrate=self.profile.baud, bytesize=serial.EIGHTBITS,
                                     parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE, timeout=0,
                                     write_timeout=self.profile.write_timeout_s)

    def open(self) -> "ModulationUnit":
        """Open the port (bounded retries) and put the unit in quiet mode."""
        import serial

        last = None
        for attempt in range(self.profile.retries + 1):
            try:
                self._serial = self._open_port()
                break
            except (serial.SerialException, OSError, ValueError) as exc:
                last = exc
                if attempt < self.profile.retries:
                    self._sleep(self.profile.retry_delay_s)
        else:
            raise DeviceAbsentError(
                f"cannot open the modulation unit ({self.profile.name}) on {self.port!r} after "
                f"{self.profile.retries + 1} tries: {last}. Check that it is plugged in and powered, and that "
                f"the port in its device profile is right (ls /dev/ttyUSB* /dev/ttyACM*)")
        self._send(QUIET, "entering quiet mode")
        return self

    def _drop_port(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except Exception:  # a dead port may fail to close; it is discarded either way
                pass
        self._serial = None

    def _state_lines(self) -> list[bytes]:
        lines = [b"\n", QUIET]  # terminate any half-sent line, then quiet mode again
        if self.state.tuning_word is not None:
            lines.append(encode_frequency(self.state.tuning_word))
        if self.state.phase_word is not None:
            lines.append(encode_phase(self.state.phase_word))
        if self.state.shutter_us is not None:
            lines.append(encode_shutter(self.state.shutter_us))
        return lines

    def _send(self, line: bytes, action: str) -> None:
        import serial

        restore = False
        last = None
        for attempt in range(self.profile.retries + 1):
            try:
                if self._serial is None:
                    self._serial = self._open_port()
                    restore = True
                if restore:
                    for previous in self._state_lines():
                        self._serial.write(previous)
                    restore = False
                self._serial.write(line)
                self._serial.flush()
                return
            except serial.SerialTimeoutException as exc:
                last = f"write timeout ({self.profile.write_timeout_s:g} s): {exc}"
            except (serial.SerialException, OSError, ValueError) as exc:
                last = f"serial error: {exc}"
            self.retries_used += 1
            self.last_fault = f"modulation unit, {action}: {last}"
            self._drop_port()
            restore = True
            if attempt < self.profile.retries:
                self._sleep(self.profile.retry_delay_s)
        raise DeviceTimeoutError(
            f"the modulation unit ({self.profile.name}) on {self.port!r} did not accept {line.strip().decode()!r} "
            f"({action}) after {self.profile.retries + 1} tries; last fault: {last}. Check its USB cable and power")

    def close(self) -> None:
        """Set the idle frequency (best effort) and close the port."""
        if self._serial is not None:
            try:
                self.idle()
            except DeviceTimeoutError:
                pass
        self._drop_port()

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # -- commands ----------------------------------------------------------------------------
    def set_frequency(self, frequency_mhz: float) -> float:
        """Set the modulation frequency (limits checked first); returns the tuned frequency (MHz)."""
        check_frequency(self.profile, frequency_mhz)
        word = tuning_word(frequency_mhz, self.profile.clock_mhz)
        if word != self.state.tuning_word:
            self._send(encode_frequency(word), f"setting {frequency_mhz:g} MHz")
            self.state.tuning_word = word
        return tuned_frequency_mhz(word, self.profile.clock_mhz)

    def set_phase_word(self, word: int) -> None:
        if word != self.state.phase_word:
            self._send(encode_phase(word), f"setting phase word {word:#06x}")
            self.state.phase_word = word

    def set_delay(self, frequency_mhz: float, delay_ns: float) -> int:
        """Delay the source by ``delay_ns`` at the (tuned) ``frequency_mhz``; returns the phase word sent."""
        word = phase_word(frequency_mhz, delay_ns)
        self.set_phase_word(word)
        return word

    def set_shutter(self, shutter_us: int, *, frame_period_us: float, subframes: int) -> None:
        """Set the laser shutter, after checking its limits and the duty cycle it gives at this frame period."""
        check_shutter(self.profile, shutter_us)
        check_duty_cycle(self.profile, shutter_us, frame_period_us, subframes)
        if shutter_us != self.state.shutter_us:
            self._send(encode_shutter(int(shutter_us)), f"setting the shutter to {shutter_us} us")
            self.state.shutter_us = int(shutter_us)

    def idle(self) -> None:
        """Set the idle frequency (``profile.idle_frequency_mhz``), as the original tool does after each capture."""
        self.set_frequency(self.profile.idle_frequency_mhz)

    def identity(self) -> dict:
        """What the metadata records about the unit (it reports nothing itself: the protocol is write-only)."""
        return {"name": self.profile.name, "port": self.port, "baud": self.profile.baud,
                "clock_mhz": self.profile.clock_mhz}
