"""Stores written in place, one slice at a time: long captures that must survive an interruption.

:func:`create_store` writes a whole store in a temporary folder and renames it into place at
the end, so an interrupted write leaves nothing. A capture that takes hours must instead keep
every finished part. :func:`create_in_place` therefore puts the store at its path at once:

1. the store is laid out in ``<out>.tmp-<12 hex>`` -- every array created at its final shape
   (unwritten chunks read as the fill value), the static arrays (axes, masks, ground truth)
   written in full, a bool array ``done`` along the *progress axis* (``frequency`` for a
   capture) all ``False``, and a record with ``complete: false`` and ``checksum: null`` --
   and renamed onto ``<out>``;
2. each slice ``i`` of the progress axis is written with :meth:`InPlaceStore.write`, then
   committed with :meth:`InPlaceStore.commit`, which sets ``done[i] = True``;
3. :meth:`InPlaceStore.finalize` checks that every slice is done, computes the content
   checksum over every array (as :func:`create_store` does) and rewrites the record with
   ``complete: true``.

Why an interruption at any moment leaves a valid partial store: zarr writes every chunk and
every metadata document to a temporary file and renames it (an atomic replace), every array
that runs along the progress axis is chunked with one slice per chunk (so writing slice ``i``
never rewrites a chunk that holds another slice), and ``done[i]`` is written last. A slice is
therefore either committed and completely on disk, or not committed -- and :func:`reopen_in_place`
continues with the slices whose ``done`` entry is ``False``; rewriting a slice that was half
written replaces every chunk of it.

A partial store opens with ``open_store(..., allow_partial=True)`` (``nlospipe info`` does so
and reports the ``done`` count); every other reader refuses it. Its ``checksum`` is null, so
``verify`` has nothing to compare until it is complete.

One writer at a time: :func:`create_in_place` and :func:`reopen_in_place` take the lock file
``<out>.lock`` (holding the writer's process id) and :meth:`InPlaceStore.close` removes it; a
lock whose process no longer runs is stale and is taken over.
"""

from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlospipe.errors import OutputExistsError, StoreError
from nlospipe.stores.schema import KINDS, ArraySpec
from nlospipe.stores.store import (
    RECORD_KEY,
    Store,
    _fill_value,
    _replace,
    _spec_for,
    build_record,
    check_output_path,
    combined_checksum,
    jsonable,
    now_utc,
    open_store,
)

DONE = "done"
"""Name of the bool array, one entry per slice of the progress axis, that marks committed slices."""


@dataclass(frozen=True)
class Planned:
    """An array to create empty: its ``shape`` and which axis (if any) is the progress axis."""

    shape: tuple[int, ...]
    progress_dim: int | None = None


def done_spec(axis: str) -> ArraySpec:
    return ArraySpec((axis,), "bool", "", f"{axis} slice written completely (stores written in place)")


def _lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


def _pid_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def take_lock(path: str | Path) -> Path:
    """Take ``<path>.lock`` for this process (refused while another live process holds it); the
    caller removes the returned file when done. What :func:`create_in_place` takes for its store."""
    return _take_lock(Path(path))


def _take_lock(path: Path) -> Path:
    lock = _lock_path(path)
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _pid_running(pid):
                raise StoreError(f"store {str(path)!r} is being written by another process (pid {pid}, lock "
                                 f"{str(lock)!r}); wait for it or stop it") from None
            lock.unlink(missing_ok=True)  # stale: its writer is gone
            continue
        with os.fdopen(fd, "w") as handle:
            handle.write(str(os.getpid()))
        return lock
    raise StoreError(f"cannot take the lock {str(lock)!r}")


class InPlaceStore:
    """A store being written in place; see the module docstring."""

    def __init__(self, path: Path, kind: str, progress_axis: str, extra_specs: dict[str, ArraySpec], lock: Path):
        import zarr

        self.path = path
        self.kind = kind
        self.progress_axis = progress_axis
        self.specs = dict(extra_specs) | {DONE: done_spec(progress_axis)}
        self.group = zarr.open_group(str(path), mode="r+")
        self._lock = lock

    # -- record ------------------------------------------------------------------------------
    @property
    def record(self) -> dict:
        return dict(dict(self.group.attrs)[RECORD_KEY])

    def _save_record(self, record: dict) -> None:
        self.group.attrs[RECORD_KEY] = jsonable(record)

    def update_metadata(self, **entries) -> None:
        """Merge ``entries`` into the record's ``metadata`` (rewritten atomically)."""
        record = self.record
        record["metadata"] = dict(record.get("metadata") or {}) | jsonable(entries)
        self._save_record(record)

    # -- progress ----------------------------------------------------------------------------
    def done(self) -> np.ndarray:
        """Bool array: which slices of the progress axis are committed."""
        return np.asarray(self.group[DONE][...], bool)

    def write(self, name: str, selection, data) -> None:
        """Write ``data`` into ``name[selection]`` (cast to the array's schema dtype)."""
        spec = _spec_for(self.kind, name, self.specs)
        self.group[name][selection] = np.asarray(data, dtype=np.dtype(spec.dtype))

    def commit(self, index: int) -> None:
        """Mark slice ``index`` as completely written (after all of its arrays)."""
        self.group[DONE][index] = True

    # -- end ---------------------------------------------------------------------------------
    def finalize(self, **metadata) -> Store:
        """Check every slice is done, write the checksum and ``complete: true``; return the opened store."""
        done = self.done()
        if not done.all():
            missing = np.flatnonzero(~done)
            raise StoreError(f"store {str(self.path)!r}: cannot finalize, {len(missing)} of {len(done)} "
                             f"{self.progress_axis} slices are not written (first: {int(missing[0])})")
        record = self.record
        record["metadata"] = dict(record.get("metadata") or {}) | jsonable(metadata)
        digests = Store(self.path, record, self.group).array_digests()
        record["checksum"] = combined_checksum(digests)
        record["array_checksums"] = {name: "sha256:" + digest.hex() for name, digest in sorted(digests.items())}
        record["complete"] = True
        record["created"] = now_utc()
        self._save_record(record)
        return open_store(self.path, self.kind)

    def close(self) -> None:
        """Release the writer's lock (the store stays as it is: partial or complete)."""
        if self._lock is not None:
            self._lock.unlink(missing_ok=True)
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def create_in_place(path: str | Path, kind: str, *, rig: dict | None, settings: dict, metadata: dict | None,
                    planned: dict[str, Planned], static: dict[str, np.ndarray], progress_axis: str,
                    progress_length: int, overwrite: bool = False, inputs=(),
                    extra_specs: dict[str, ArraySpec] | None = None) -> InPlaceStore:
    """Lay out a partial store at ``path`` (see the module docstring) and return its writer.

    ``planned`` arrays are created empty (one slice per chunk along their ``progress_dim``),
    ``static`` arrays are written in full. Together they must include every array the kind
    requires. With ``overwrite`` an existing store at ``path`` is replaced now (a store written
    in place cannot keep the old one until the new one is complete).
    """
    import zarr

    if kind not in KINDS:
        raise ValueError(f"unknown store kind {kind!r}; known: {sorted(KINDS)}")
    path = check_output_path(path, overwrite, inputs, kind)
    specs = dict(extra_specs or {}) | {DONE: done_spec(progress_axis)}
    missing = sorted(set(KINDS[kind]) - set(planned) - set(static))
    if missing:
        raise ValueError(f"a {kind!r} store needs arrays {missing}")
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = _take_lock(path)
    tmp = path.with_name(f"{path.name}.tmp-{uuid.uuid4().hex[:12]}")
    try:
        group = zarr.open_group(str(tmp), mode="w")
        for name, plan in planned.items():
            spec = _spec_for(kind, name, specs)
            if len(plan.shape) != len(spec.axes):
                raise ValueError(f"array {name!r} must have {len(spec.axes)} axes {spec.axes}, got shape {plan.shape}")
            if plan.progress_dim is not None and plan.shape[plan.progress_dim] != progress_length:
                raise ValueError(f"array {name!r}: axis {plan.progress_dim} must have {progress_length} entries")
            chunks = tuple(1 if i == plan.progress_dim else max(1, n) for i, n in enumerate(plan.shape))
            dtype = np.dtype(spec.dtype)
            array = group.create_array(name, shape=plan.shape, dtype=dtype, chunks=chunks,
                                       fill_value=_fill_value(dtype))
            array.attrs.update({"axes": list(spec.axes), "units": spec.units, "description": spec.doc})
        for name, data in list(static.items()) + [(DONE, np.zeros(progress_length, bool))]:
            spec = _spec_for(kind, name, specs)
            data = np.asarray(data, dtype=np.dtype(spec.dtype))
            if data.ndim != len(spec.axes):
                raise ValueError(f"array {name!r} must have {len(spec.axes)} axes {spec.axes}, got shape {data.shape}")
            chunks = (1,) if name == DONE else tuple(max(1, n) for n in data.shape)
            array = group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks,
                                       fill_value=_fill_value(data.dtype))
            if data.size and name != DONE:
                array[...] = data
            array.attrs.update({"axes": list(spec.axes), "units": spec.units, "description": spec.doc})
        metadata = dict(metadata or {}) | {"progress": {"array": DONE, "axis": progress_axis, "total": progress_length}}
        group.attrs[RECORD_KEY] = build_record(kind, rig=rig, settings=settings, inputs=inputs, metadata=metadata,
                                               complete=False, checksum=None)
        _replace(tmp, path, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        lock.unlink(missing_ok=True)
        raise
    return InPlaceStore(path, kind, progress_axis, specs, lock)


def reopen_in_place(path: str | Path, kind: str, extra_specs: dict[str, ArraySpec] | None = None) -> InPlaceStore:
    """Open a partial store written by :func:`create_in_place` to continue writing it."""
    path = Path(path)
    store = open_store(path, kind, allow_partial=True)
    if store.record.get("complete"):
        raise OutputExistsError(f"store {str(path)!r} is already complete; there is nothing to resume")
    progress = store.metadata.get("progress") or {}
    if progress.get("array") != DONE or not store.has(DONE):
        raise StoreError(f"store {str(path)!r} is partial but was not written in place (no '{DONE}' array); "
                         f"it cannot be resumed, re-create it")
    lock = _take_lock(path)
    return InPlaceStore(path, kind, progress["axis"], dict(extra_specs or {}), lock)
