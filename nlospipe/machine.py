"""What machine a benchmark ran on, for its report."""

from __future__ import annotations

import platform
from pathlib import Path

NUMERIC_PACKAGES = ("numpy", "scipy", "numba")
"""The packages whose versions change the numbers a benchmark reports (floating-point order, solvers,
compiled kernels): a fresh environment with newer ones moved the demo's paper-rig scores from
0.4624 / 0.1586 to 0.4409 / 0.1574 on unchanged code (docs/benchmarks.md, session 16)."""


def numeric_stack() -> str:
    """``"numpy <v>, scipy <v>, numba <v>"`` as installed (``not installed`` where one is absent)."""
    from importlib.metadata import PackageNotFoundError, version

    def installed(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    return ", ".join(f"{name} {installed(name)}" for name in NUMERIC_PACKAGES)


def machine_description() -> str:
    """``"<CPU model>, <cores> cores, <RAM> GiB RAM, Python <version>, numpy <v>, scipy <v>, numba <v>"``
    (Linux: the CPU from /proc/cpuinfo; :func:`numeric_stack`)."""
    import os

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (f"{cpu}, {os.cpu_count()} cores, {mem_gb:.0f} GiB RAM, Python {platform.python_version()}, "
            f"{numeric_stack()}")
