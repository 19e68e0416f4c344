"""Replace a set of files in a folder all or none: the output of a command that writes files
(``render``'s figures, ``simulate target``'s images), not a store.

The new files are written into a hidden staging folder inside the output (so every move is a
rename on one filesystem), then :func:`swap_in_files` renames the old ones aside and the new ones
in, with Ctrl-C and SIGTERM held back (:class:`signals_held`) so that no signal can leave half of
each set; any error on the way puts the old files back.
"""

from __future__ import annotations

import shutil
import time
import uuid
from pathlib import Path

STALE_AFTER_S = 3600
"""Hidden folders of a run that was killed (``kill -9``) are removed by a later run after this long."""


def write_file_set(out: Path, prefix: str, write):
    """Run ``write(staging)`` (it fills the hidden folder ``out/.<prefix>-<hex>`` and returns
    ``(result, names)``), then swap ``names`` into ``out`` all or none (:func:`swap_in_files`, signals
    held back); returns ``result``. ``out`` is made if needed and removed again when this call made
    it and nothing was swapped in; hidden folders older than :data:`STALE_AFTER_S` are removed."""
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(f".{prefix}-*"):
        if time.time() - stale.stat().st_mtime > STALE_AFTER_S:
            shutil.rmtree(stale, ignore_errors=True)
    staging = out / f".{prefix}-{uuid.uuid4().hex[:12]}"  # inside the output: the moves stay on its filesystem
    backup = out / f".{prefix}-old-{uuid.uuid4().hex[:12]}"
    staging.mkdir()
    moved = False
    try:
        result, names = write(staging)
        with signals_held():  # a Ctrl-C now is delivered once the folder holds one whole set
            swap_in_files(staging, backup, out, names)
            moved = True
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        shutil.rmtree(backup, ignore_errors=True)
        if created and not moved:
            shutil.rmtree(out, ignore_errors=True)  # the folder this call made, still empty
    return result


def swap_in_files(staging: Path, backup: Path, out: Path, names) -> None:
    """Move the complete files ``names`` from ``staging`` into ``out``, all or none: the old ones are
    first renamed into ``backup`` (a new hidden folder of ``out``), then the new ones renamed in,
    and any failure on the way puts every old file back. Renames only; the caller holds back
    Ctrl-C and SIGTERM meanwhile (:class:`signals_held`) and deletes ``backup`` afterwards."""
    backup.mkdir()
    try:
        for name in names:
            if (out / name).exists():
                (out / name).rename(backup / name)
        for name in names:
            (staging / name).rename(out / name)
    except BaseException:
        for name in names:  # back out the new files, then restore the old ones
            if (out / name).exists() and not (staging / name).exists():
                (out / name).rename(staging / name)
            if (backup / name).exists():
                (backup / name).rename(out / name)
        raise


class signals_held:
    """Block SIGINT and SIGTERM in this thread for a short critical section; a signal that arrives
    meanwhile is delivered when the section ends (POSIX; elsewhere the section is not shielded)."""

    def __enter__(self):
        import signal

        self._before = None
        if hasattr(signal, "pthread_sigmask"):
            self._before = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})

    def __exit__(self, *exc):
        import signal

        if self._before is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, self._before)
