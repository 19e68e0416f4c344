"""Where ``reconstruct`` keeps its operator cache, and ``nlospipe cache list|clean`` over it.

A sparse ``P`` is stored as ``P-<geometry hash>.zarr`` (an ``operator`` store, 0.1-2 GB) and reused
by any later reconstruction with the same geometry. The folder is, first match wins:

1. ``--cache-dir DIR``;
2. the environment variable :data:`CACHE_ENV` (``NLOSPIPE_CACHE``);
3. ``operators/`` beside the input store (so a dataset's folder carries its operators);
4. when that folder cannot be written (a read-only dataset): :func:`user_cache_dir`, with a note.

An explicit folder (1 or 2) that cannot be written is refused before any work. Writes go through
:func:`nlospipe.stores.store.create_store` (a temporary ``.tmp-<hex>`` folder renamed into place),
so an interrupted write leaves a temporary and never a half cache entry; ``cache clean`` removes
temporaries older than an hour (a younger one may belong to a running write).
"""

from __future__ import annotations

import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from nlospipe.errors import NlosError
from nlospipe.stores.store import STALE_TEMPORARY_S

CACHE_ENV = "NLOSPIPE_CACHE"
"""Environment variable naming the operator cache folder."""



def user_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/nlospipe/operators``, default ``~/.cache/nlospipe/operators``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "nlospipe" / "operators"


def writable(folder: Path) -> bool:
    """:func:`nlospipe.stores.store.folder_writable` (kept here so tests can stand in for it)."""
    from nlospipe.stores.store import folder_writable

    return folder_writable(folder)


def resolve_cache_dir(input_path: str | Path, explicit: str | Path | None = None) -> tuple[Path, str | None]:
    """The operator cache folder for a reconstruction of ``input_path`` (module docstring), and a
    note to print when it is not the usual one (None otherwise)."""
    chosen = explicit or os.environ.get(CACHE_ENV) or None
    if chosen:
        folder = Path(chosen).expanduser()
        how = "--cache-dir" if explicit else f"${CACHE_ENV}"
        from nlospipe.stores.store import holds_store_record

        inside = next((p for p in (folder, *folder.resolve().parents) if holds_store_record(p)), None)
        if inside is not None:
            raise NlosError(f"the operator cache folder {str(folder)!r} ({how}) is inside the store {str(inside)!r}; "
                            f"operators written there would damage it (its checksum). Choose a folder of its own")
        if not writable(folder):
            raise NlosError(f"the operator cache folder {str(folder)!r} ({how}) cannot be written; choose a "
                            f"writable one")
        return folder, None
    beside = Path(input_path).resolve().parent / "operators"
    if writable(beside):
        return beside, None
    fallback = user_cache_dir()
    if not writable(fallback):
        return fallback, (f"note: neither {str(beside)!r} nor {str(fallback)!r} can be written; the operator is "
                          f"not cached (pass --cache-dir or set ${CACHE_ENV})")
    return fallback, (f"note: the input's folder is read-only; caching the operator in {str(fallback)!r} "
                      f"(--cache-dir or ${CACHE_ENV} choose another)")


@dataclass(frozen=True)
class CacheEntry:
    """One item of a cache folder: a cached operator, or a temporary left by an interrupted write."""

    path: Path
    kind: str              # "operator", "temporary" or "damaged"
    bytes: int
    age_s: float           # since last modification
    detail: str = ""


def _folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def default_dirs() -> list[Path]:
    """What ``cache list`` looks at without arguments: ``$NLOSPIPE_CACHE``, the user cache folder,
    the current directory's ``operators/`` (beside inputs read from here) and every ``operators/``
    folder under its ``run/``."""
    dirs = []
    if os.environ.get(CACHE_ENV):
        dirs.append(Path(os.environ[CACHE_ENV]).expanduser())
    dirs.append(user_cache_dir())
    dirs.append(Path("operators"))
    run = Path("run")
    if run.is_dir():
        dirs.extend(sorted(p for p in run.rglob("operators") if p.is_dir()))
    return [d for d in dirs if d.is_dir()]


def default_dirs_text() -> str:
    """The folders :func:`default_dirs` searches, in words (for messages)."""
    return (f"${CACHE_ENV}, {user_cache_dir()}, ./operators and every operators/ folder under ./run "
            f"(pass the folders to search others)")


def list_entries(dirs: list[Path]) -> list[CacheEntry]:
    """Every cached operator and stale-or-running temporary in ``dirs`` (each a cache folder)."""
    from nlospipe.stores.store import StoreError, open_store

    now = time.time()
    entries = []
    for folder in dirs:
        for path in sorted(Path(folder).glob("P-*")):
            if not path.is_dir():
                continue
            age = now - path.stat().st_mtime
            size = _folder_bytes(path)
            if ".tmp-" in path.name or ".old-" in path.name:
                state = "left from an interrupted write" if age > STALE_TEMPORARY_S else "being written (young)"
                entries.append(CacheEntry(path, "temporary", size, age, state))
                continue
            try:
                store = open_store(path, "operator")
            except StoreError as exc:
                entries.append(CacheEntry(path, "damaged", size, age, str(exc)))
                continue
            grid = store.metadata.get("grid", {}).get("shape_zyx")
            oshape = store.metadata.get("oshape")
            detail = f"grid {grid} (z, y, x), data {oshape} (patches, bins)" if grid and oshape else ""
            entries.append(CacheEntry(path, "operator", size, age, detail))
    return entries


def clean(dirs: list[Path], older_than_days: float | None = None, everything: bool = False) -> list[CacheEntry]:
    """Remove from ``dirs``: stale temporaries and damaged entries always; operators not modified for
    ``older_than_days`` days, or all with ``everything``. Returns what was removed."""
    removed = []
    for entry in list_entries(dirs):
        stale = entry.kind == "temporary" and entry.age_s > STALE_TEMPORARY_S
        old = entry.kind == "operator" and (everything or (older_than_days is not None
                                                            and entry.age_s > older_than_days * 86400.0))
        if stale or entry.kind == "damaged" or old:
            shutil.rmtree(entry.path, ignore_errors=True)
            removed.append(entry)
    return removed


LOCK_WAIT_S = 1800.0
"""How long a process waits for another one building the same operator before taking over."""


@contextmanager
def building(cache: Path, progress=None, poll_s: float = 0.5):
    """Hold ``<cache>.lock`` while the operator ``cache`` is looked up or built, so that two tasks
    (``nlospipe batch``, two shells) never build the same operator: the second waits, then finds it
    cached. The lock file holds ``host:pid``; a lock of a process no longer running on this host,
    or older than :data:`LOCK_WAIT_S`, is stale and taken over."""
    import socket

    lock = cache.with_name(cache.name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    me = f"{socket.gethostname()}:{os.getpid()}"
    waited = False
    while True:
        try:
            handle = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if _stale(lock):
                lock.unlink(missing_ok=True)
                continue
            if not waited and progress is not None:
                progress.note(f"waiting: another process is building the operator {str(cache)!r}")
            waited = True
            time.sleep(poll_s)
            continue
        with os.fdopen(handle, "w") as out:
            out.write(me)
        break
    try:
        yield
    finally:
        try:
            if lock.read_text().strip() == me:   # a waiter that judged it stale may have taken it over
                lock.unlink(missing_ok=True)
        except OSError:
            pass


def _stale(lock: Path) -> bool:
    import socket

    try:
        owner = lock.read_text().strip()
        age = time.time() - lock.stat().st_mtime
    except OSError:
        return False          # gone meanwhile: try again
    host, _, pid = owner.rpartition(":")
    if age > LOCK_WAIT_S:
        return True
    if host == socket.gethostname() and pid.isdigit():
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False
    return False
