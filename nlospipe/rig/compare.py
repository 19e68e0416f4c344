"""Whether two rig records describe the same rig, and if not, which settings differ.

A rig record is the plain form a store keeps (``Rig.to_dict()``: sections of settings, file
references made absolute). Two records of one rig can still differ in their file references: a
rig file copied to the workstation, beside a copy of its correlation file, records another
absolute path than the lab PC did. A file reference therefore compares equal when both name a
file of the same name and, where both files can be read here, with the same bytes (SHA-256); the
path itself plays no part. Every other setting compares by value.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from nlospipe.errors import NlosError

MEASUREMENT_SECTIONS = ("camera", "laser", "wall", "pmd", "sensor")
"""The sections a capture and its calibration must share: geometry, modulation and the sensor
(whose gain and integration time scale ``C``)."""

DATA_SECTIONS = ("wall", "camera", "laser", "volume", "pmd", "sensor", "ambient")
"""Every section that shapes a capture's data (all but ``name`` and ``description``)."""

FILE_REFERENCES = {("pmd", "correlation_file"), ("wall", "measured_map")}
"""Settings that name a file rather than hold a value."""


def _digest(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _same_file(a, b) -> bool:
    if a == b:
        return True
    if not a or not b or Path(a).name != Path(b).name:
        return False
    digest_a, digest_b = _digest(Path(a)), _digest(Path(b))
    return digest_a is None or digest_b is None or digest_a == digest_b


def rig_differences(rig_a: dict | None, rig_b: dict | None, sections=MEASUREMENT_SECTIONS) -> list[str]:
    """``"[section] key: A against B"`` for every setting of ``sections`` that differs between the
    two records (module docstring for file references); empty when they describe the same rig."""
    found = []
    for section in sections:
        a, b = (rig_a or {}).get(section), (rig_b or {}).get(section)
        if not isinstance(a, dict) or not isinstance(b, dict):
            if a != b:
                found.append(f"[{section}]: {a!r} against {b!r}")
            continue
        for key in sorted(set(a) | set(b)):
            if (section, key) in FILE_REFERENCES:
                if not _same_file(a.get(key), b.get(key)):
                    found.append(f"[{section}] {key}: {a.get(key)!r} against {b.get(key)!r}")
            elif a.get(key) != b.get(key):
                found.append(f"[{section}] {key}: {_short(a.get(key))} against {_short(b.get(key))}")
    return found


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def check_same_rig(rig_a: dict | None, rig_b: dict | None, label_a: str, label_b: str,
                   advice: str = "calibrate and capture on the same rig", sections=MEASUREMENT_SECTIONS) -> None:
    """Raise :class:`NlosError` naming the settings in which two rig records differ."""
    found = rig_differences(rig_a, rig_b, sections)
    if found:
        more = f" (and {len(found) - 3} more)" if len(found) > 3 else ""
        raise NlosError(f"mismatched rig: {label_a} and {label_b} differ in {'; '.join(found[:3])}{more}; {advice}")
