"""Faults the emulators can inject, written ``KIND[@AT][xCOUNT]`` (e.g. ``usb-disconnect@40x2``).

=================  ======================================================================
kind               effect
=================  ======================================================================
serial-absent      opening the unit's port fails (COUNT times; default: always)
serial-timeout     write number AT (0-based, counting every write) and the next COUNT - 1
                   raise pyserial's ``SerialTimeoutException``
usb-absent         the camera is not enumerated (COUNT discoveries; default: always)
usb-disconnect     the camera vanishes when it would deliver frame AT (0-based, counting
                   every frame it generates) and stays away for COUNT discoveries
                   (default 1; ``x*``: for good)
usb-timeout        the bulk read that would deliver frame AT times out (COUNT times)
short-frame        the transfer carrying frame AT is cut in the middle of that frame
corrupt-header     frame AT is sent with a damaged header (first magic byte changed)
outlier-frame      frame AT is valid but every pixel of its first sub-frame is raised by
                   400 DN (a glitch the outlier rejection must catch)
=================  ======================================================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from nlospipe.errors import SettingsError

KINDS = ("serial-absent", "serial-timeout", "usb-absent", "usb-disconnect", "usb-timeout", "short-frame",
         "corrupt-header", "outlier-frame")
PERMANENT_BY_DEFAULT = ("serial-absent", "usb-absent")
_SPEC = re.compile(r"^(?P<kind>[a-z-]+)(@(?P<at>\d+))?(x(?P<count>\d+|\*))?$")


@dataclass(frozen=True)
class Fault:
    """One injected fault; ``count`` None means for good."""

    kind: str
    at: int = 0
    count: int | None = 1

    def covers(self, n: int) -> bool:
        """Whether event number ``n`` (a write or a frame) is hit."""
        return n >= self.at and (self.count is None or n < self.at + self.count)

    def __str__(self) -> str:
        return f"{self.kind}@{self.at}x{'*' if self.count is None else self.count}"


def parse_fault(spec: str) -> Fault:
    """Parse ``KIND[@AT][xCOUNT]``; a :class:`SettingsError` names a bad spec."""
    match = _SPEC.match(spec.strip())
    if not match or match["kind"] not in KINDS:
        raise SettingsError(f"bad fault {spec!r}: write KIND[@AT][xCOUNT] with KIND one of {', '.join(KINDS)}")
    count = match["count"]
    if count is None:
        count_value = None if match["kind"] in PERMANENT_BY_DEFAULT else 1
    else:
        count_value = None if count == "*" else int(count)
    return Fault(match["kind"], int(match["at"] or 0), count_value)


def parse_faults(specs) -> tuple[Fault, ...]:
    return tuple(spec if isinstance(spec, Fault) else parse_fault(spec) for spec in specs or ())
