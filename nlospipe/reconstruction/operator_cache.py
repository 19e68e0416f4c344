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

import numpy as np

from nlospipe.errors import NlosError, SettingsError, StoreError
from nlospipe.forward.operator import (
    ProceduralTransport,
    SparseTransport,
    TransportGeometry,
    build_sparse,
    estimate_sparse_bytes,
)
from nlospipe.progress import QUIET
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
    ``older_than_days`` days, or all with ``everything``. Returns what was removed; an
    ``older_than_days`` below 0 or not a number is refused before anything is removed."""
    if older_than_days is not None and not (isinstance(older_than_days, (int, float)) and older_than_days >= 0):
        raise SettingsError(f"older_than_days: must be >= 0 days, got {older_than_days}")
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


def _load_cached(path: Path, geom: TransportGeometry):
    from nlospipe.stores.store import open_store

    store = open_store(path, "operator")
    if store.metadata.get("geometry_hash") != geom.geometry_hash():
        return None
    import scipy.sparse as sp

    matrix = sp.csr_matrix((store.array("data"), store.array("indices"), store.array("indptr")),
                           shape=(geom.n_pixels * geom.n_bins, geom.grid.size))
    return SparseTransport(matrix, oshape=geom.oshape, ishape=geom.ishape)


ONE_PASS_MEMORY_FACTOR = 0.5
"""Memory of the one-pass gradient kernel (:mod:`nlospipe.forward.gradient_kernel`) over the CSR
matrix's own 8 bytes a non-zero: its renumbered column indices, 2 or 4 bytes, counted at 4."""


def build_operator(geom: TransportGeometry, form: str = "sparse", cache_dir: Path | None = None,
                   max_memory_gb: float = 8.0, progress=QUIET, transpose: bool = True, one_pass: bool = False):
    """``P`` as a linear operator: ``form`` is ``"sparse"`` (cached CSR) or ``"procedural"``.

    The sparse form first estimates its memory; above ``max_memory_gb`` it refuses with
    an error that suggests the procedural form or a coarser grid. What the solve will hold
    besides the matrix: ``transpose``, ``P^T`` (ADMM, or a data term ``C P`` or ``B P``: once more
    the matrix); ``one_pass``, the one-pass gradient kernel (a data term that is ``P`` itself with
    row weights: :data:`ONE_PASS_MEMORY_FACTOR` of the matrix). NNLS on a transient with its
    weights holds ``1.5`` times the matrix, ADMM there ``2.5``, a capture's solve ``2``. With
    ``cache_dir`` the matrix is stored as ``P-<hash>.zarr`` there and reused while the geometry
    hash matches.
    Returns ``(operator, info)`` with ``info`` a dict for the volume store's record.
    """
    info = {"form": form, "geometry_hash": geom.geometry_hash(), "kernel": geom.kernel,
            "patches": geom.n_pixels, "bins": geom.n_bins, "voxels": geom.grid.size,
            "active_voxels": int(geom.active_mask().sum())}
    if form == "procedural":
        return ProceduralTransport(geom), info | {"reused": False}
    if form != "sparse":
        raise SettingsError(f"operator form must be 'sparse' or 'procedural', got {form!r}")
    estimate = estimate_sparse_bytes(geom)
    info["estimated_bytes"] = int(estimate)
    factor = 1.0 + (1.0 if transpose else 0.0) + (ONE_PASS_MEMORY_FACTOR if one_pass else 0.0)
    need_gb = factor * estimate / 1e9
    held = [name for name, on in (("its transpose", transpose), ("the gradient kernel's indices", one_pass)) if on]
    progress.note(f"operator P: {geom.n_pixels} patches x {geom.n_bins} bins x {info['active_voxels']} voxels, "
                  f"estimated {estimate / 1e9:.2f} GB (x{factor:g} in the solve"
                  f"{' with ' + ' and '.join(held) if held else ''})")
    if need_gb > max_memory_gb:
        raise NlosError(f"the sparse operator needs about {need_gb:.1f} GB, above --max-memory {max_memory_gb:g} GB; "
                        f"use --operator procedural (matrix-free, slower) or a coarser grid (--voxel-size) "
                        f"or larger wall patches (--pixel-bin)")
    cache = None if cache_dir is None else Path(cache_dir) / f"P-{geom.geometry_hash()[:16]}.zarr"
    if cache is None:
        return _build(geom, None, info, progress)
    with building(cache, progress):     # one builder per operator; the others wait and reuse it
        return _build(geom, cache, info, progress)


def _build(geom: TransportGeometry, cache: Path | None, info: dict, progress):
    """Load ``P`` from ``cache`` if it holds this geometry's, else build it (and cache it)."""
    if cache is not None and cache.exists():
        try:
            op = _load_cached(cache, geom)
        except StoreError:
            op = None
        if op is not None:
            progress.note(f"reusing cached operator {cache}")
            return op, info | {"reused": True, "cache": str(cache), "nnz": int(op.matrix.nnz)}
    with progress.task("building P", total=geom.n_pixels) as advance:
        last = [0]

        def report(done, total):
            advance(done - last[0])
            last[0] = done

        matrix = build_sparse(geom, progress=report)
    # P^T (for ADMM's adjoint) is built on first use: NNLS takes one pass over P and never needs it
    op = SparseTransport(matrix, oshape=geom.oshape, ishape=geom.ishape,
                         transpose_geom=geom if geom.kernel == "linear" else None)
    if cache is not None:
        from nlospipe.stores.store import create_store

        try:
            with create_store(cache, "operator", rig=None, settings={"kernel": geom.kernel},
                              metadata={"geometry_hash": geom.geometry_hash(), "shape": list(matrix.shape),
                                        "grid": geom.grid.to_dict(), "oshape": list(geom.oshape)},
                              overwrite=True) as out:
                out.put("data", matrix.data)
                out.put("indices", matrix.indices)
                out.put("indptr", matrix.indptr.astype(np.int64))
        except (OSError, StoreError) as exc:  # disk full, a read-only folder: the operator is in memory
            progress.note(f"note: could not cache the operator in {str(cache.parent)!r} "
                          f"({getattr(exc, 'strerror', None) or exc}); continuing without the cache")
            cache = None
    return op, info | {"reused": False, "cache": str(cache) if cache else None, "nnz": int(matrix.nnz)}
