"""What machine a benchmark ran on, for its report."""

from __future__ import annotations

import platform
from pathlib import Path


def machine_description() -> str:
    """``"<CPU model>, <cores> cores, <RAM> GiB RAM, Python <version>"`` (Linux: the CPU from /proc/cpuinfo)."""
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
    return f"{cpu}, {os.cpu_count()} cores, {mem_gb:.0f} GiB RAM, Python {platform.python_version()}"
