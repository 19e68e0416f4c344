"""Create, open and validate nlospipe stores (zarr 3 directory groups).

Provenance record
-----------------
The root group attribute ``nlospipe`` is a JSON object::

    kind            one of schema.KINDS
    schema_version  int, the format this store follows (schema.SCHEMA_VERSION when written)
    id              uuid4 string, unique per store
    created         ISO 8601 UTC time the write finished
    package_version nlospipe version that wrote it
    command         the command line that wrote it, program name first, shell-quoted with
                    shlex.join so it can be pasted back into a shell (for reproductions)
    complete        true once every array is written (false: an interrupted or partial store)
    rig             the rig settings (plain dict) or null
    settings        the settings of the stage that wrote it
    inputs          [{id, kind, path, checksum}] of every store it was made from
    metadata        kind-specific attributes (voxel grid, geometry hash, ...)
    checksum        "sha256:<hex>" over every array (name, dtype, shape, bytes; sorted by name);
                    null in a partial store written in place (nlospipe.stores.inplace)

Atomic writes
-------------
A store is written into a sibling folder ``<out>.tmp-<uuid>`` and renamed onto ``<out>``
only after its last array and its record are on disk, so an interrupted write leaves a
``.tmp-`` folder and never a store that looks complete. An existing ``<out>`` is replaced
only with ``overwrite=True``, and only after the new store is complete: it is renamed to
``<out>.old-<hex>`` (renamed back if the second rename fails), the new store onto ``<out>``,
and the old one deleted. A kill between those two renames leaves no ``<out>``; ``open_store``
then names the ``.old-`` (and complete ``.tmp-``) sibling and the ``mv`` that recovers it.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import shlex
import shutil
import sys
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from glob import escape as glob_escape
from pathlib import Path
from typing import Iterator

import numpy as np

from nlospipe import __version__
from nlospipe.errors import OutputExistsError, StoreError
from nlospipe.stores.schema import KINDS, SCHEMA_VERSION, TRUTH_ARRAYS, ArraySpec

RECORD_KEY = "nlospipe"
OLD_INFIX = ".old-"
"""``<out>.old-<12 hex>``: the previous store while ``--overwrite`` swaps the new one into place."""


def jsonable(value):
    """Numpy scalars, arrays, tuples and paths as plain JSON types (recursively)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _array_digest(hasher, name: str, data: np.ndarray) -> None:
    data = np.ascontiguousarray(data)
    if data.dtype.byteorder == ">":
        data = data.astype(data.dtype.newbyteorder("<"))
    hasher.update(f"{name}:{data.dtype.str}:{data.shape};".encode())
    hasher.update(data.tobytes())


def _spec_for(kind: str, name: str, extra: dict[str, ArraySpec]) -> ArraySpec:
    for table in (extra, KINDS[kind], TRUTH_ARRAYS):
        if name in table:
            return table[name]
    raise ValueError(f"array {name!r} has no spec for a {kind!r} store; pass it in extra_specs")


def folder_writable(folder: str | Path) -> bool:
    """Whether a file can be created in ``folder`` (or, where it does not exist yet, in its nearest
    existing parent, which would hold it): tried, not guessed from permission bits (root, read-only
    mounts)."""
    import tempfile

    folder = Path(folder)
    while not folder.exists():
        if folder.parent == folder:
            return False
        folder = folder.parent
    if not folder.is_dir():
        return False
    try:
        handle, probe = tempfile.mkstemp(prefix=".nlospipe-write-test-", dir=folder)
    except OSError:
        return False
    os.close(handle)
    os.unlink(probe)
    return True


def _read_record(path: str | Path) -> dict | None:
    """The record in the folder ``path``'s ``zarr.json`` (complete or not), None when there is none."""
    try:
        record = json.loads((Path(path) / "zarr.json").read_text())["attributes"][RECORD_KEY]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return record if isinstance(record, dict) else None


def holds_store_record(path: str | Path) -> bool:
    """Whether the folder ``path`` is an nlospipe store: its ``zarr.json`` carries our record
    (complete or not, so that an interrupted store can be replaced)."""
    return _read_record(path) is not None


def _same_path(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def check_output_path(path: str | Path, overwrite: bool, inputs=(), kind: str | None = None) -> Path:
    """Fail early, before any work: when ``path`` is one of the ``inputs`` (stores or paths; writing
    it would destroy the input), when it exists and ``overwrite`` is false, when ``overwrite``
    would replace something other than a store (a file, or a folder that is neither empty nor an
    nlospipe store: its contents would be deleted) or, given the ``kind`` the command writes, a
    store of another kind (a capture taken for a volume's old path: hours of measurement lost to a
    typo), or when its folder cannot be written."""
    path = Path(path)
    for source in inputs:
        source_path = Path(getattr(source, "path", source))
        if _same_path(source_path, path):
            raise StoreError(f"output {str(path)!r} is this command's input {str(source_path)!r}; writing it would "
                             f"destroy the input. Choose another -o")
    existing = _read_record(path) if kind is not None and path.is_dir() else None
    if existing is not None and existing.get("kind") not in (None, kind):
        raise StoreError(f"output {str(path)!r} holds a {existing.get('kind')} store, and this command writes a "
                         f"{kind} store; --overwrite replaces a store of the same kind only. Remove it yourself "
                         f"if it is no longer needed, or choose another -o")
    if path.exists() and not overwrite:
        raise OutputExistsError(f"output {str(path)!r} already exists; pass --overwrite to replace it")
    if path.exists() and not path.is_dir():
        raise StoreError(f"output {str(path)!r} exists and is not a store folder; refusing to replace it")
    if path.exists() and any(path.iterdir()) and not holds_store_record(path):
        raise StoreError(f"output {str(path)!r} is a folder that is not an nlospipe store; --overwrite would delete "
                         f"what it holds, so it is refused. Remove the folder yourself or choose another -o")
    if not folder_writable(path.parent):
        raise StoreError(f"cannot write the output {str(path)!r}: its folder {str(path.parent)!r} cannot be written "
                         f"(read-only, or a file is in the way); choose another -o")
    return path


class StoreWriter:
    """Collects the arrays of one store in a temporary folder; see :func:`create_store`."""

    def __init__(self, tmp_path: Path, kind: str, extra_specs: dict[str, ArraySpec]):
        import zarr

        self.tmp_path = tmp_path
        self.kind = kind
        self.extra_specs = extra_specs
        self.group = zarr.open_group(str(tmp_path), mode="w")
        self._digests: dict[str, tuple] = {}
        self.written: set[str] = set()

    def put(self, name: str, data, chunks: tuple[int, ...] | None = None) -> None:
        """Write array ``name`` (may contain ``/`` for a sub-group) with its schema's axes and units."""
        spec = _spec_for(self.kind, name, self.extra_specs)
        data = np.asarray(data, dtype=np.dtype(spec.dtype))
        if data.ndim != len(spec.axes):
            raise ValueError(f"array {name!r} must have {len(spec.axes)} axes {spec.axes}, got shape {data.shape}")
        if chunks is None:
            chunks = _default_chunks(data)
        array = self.group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks,
                                        fill_value=_fill_value(data.dtype))
        if data.size:
            array[...] = data
        array.attrs.update({"axes": list(spec.axes), "units": spec.units, "description": spec.doc})
        self._digests[name] = array_digest(name, data)
        self.written.add(name)

    def checksum(self) -> str:
        return combined_checksum(self._digests)

    def array_checksums(self) -> dict[str, str]:
        return {name: "sha256:" + digest.hex() for name, digest in self._digests.items()}


def combined_checksum(digests: dict[str, bytes]) -> str:
    """The store's content checksum: sha256 over the per-array digests in name order."""
    combined = hashlib.sha256()
    for name in sorted(digests):
        combined.update(digests[name])
    return "sha256:" + combined.hexdigest()


def array_digest(name: str, data: np.ndarray) -> bytes:
    """sha256 of one array's name, dtype, shape and bytes (little-endian)."""
    hasher = hashlib.sha256()
    _array_digest(hasher, name, data)
    return hasher.digest()


_VERIFY_READS = [True]


def set_read_verification(enabled: bool) -> None:
    """Whether stores opened from now on check each array against its recorded checksum as it is
    read (:meth:`Store.array`; on by default, ``--no-verify`` turns it off)."""
    _VERIFY_READS[0] = bool(enabled)


def _fill_value(dtype: np.dtype):
    if dtype.kind == "b":
        return False
    if dtype.kind == "f":
        return 0.0
    return 0


def _default_chunks(data: np.ndarray) -> tuple[int, ...]:
    """Chunks of about 16 MiB, split along the first axis."""
    if data.ndim == 0 or data.size == 0:
        return tuple(max(1, s) for s in data.shape)
    row_bytes = max(1, data[0].nbytes if data.shape[0] else data.itemsize)
    rows = int(max(1, min(data.shape[0], (16 << 20) // row_bytes)))
    return (rows,) + tuple(max(1, s) for s in data.shape[1:])


def now_utc() -> str:
    """The current UTC time, ISO 8601 to the second (the record's ``created``)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _program() -> str:
    """The command's name as a user would type it: ``nlospipe`` also for ``python -m nlospipe``
    (what batch runs), whose ``argv[0]`` is the package's ``__main__.py``."""
    name = Path(sys.argv[0]).name
    return "nlospipe" if name == "__main__.py" and Path(sys.argv[0]).parent.name == "nlospipe" else name


def build_record(kind: str, *, rig: dict | None, settings: dict, inputs=(), metadata: dict | None = None,
                 complete: bool, checksum: str | None, array_checksums: dict[str, str] | None = None) -> dict:
    """A provenance record (see the module docstring), checked to be plain JSON."""
    record = {
        "kind": kind,
        "schema_version": SCHEMA_VERSION,
        "id": str(uuid.uuid4()),
        "created": now_utc(),
        "package_version": __version__,
        "command": shlex.join([_program(), *sys.argv[1:]]),
        "complete": complete,
        "rig": jsonable(rig),
        "settings": jsonable(settings),
        "inputs": [store.reference() for store in inputs],
        "metadata": jsonable(metadata or {}),
        "checksum": checksum,
    }
    if array_checksums is not None:
        record["array_checksums"] = dict(sorted(array_checksums.items()))
    json.dumps(record)  # fail here, not in zarr, on anything that is not JSON
    return record


@contextmanager
def create_store(path: str | Path, kind: str, *, rig: dict | None, settings: dict,
                 inputs: list["Store"] | tuple = (), metadata: dict | None = None,
                 overwrite: bool = False, extra_specs: dict[str, ArraySpec] | None = None
                 ) -> Iterator[StoreWriter]:
    """Write a store atomically::

        with create_store("run/x.zarr", "transient", rig=..., settings=...) as out:
            out.put("transient", i)
            ...

    On a clean exit every required array must have been written; the record is saved
    and the folder renamed onto ``path``. On an exception the temporary folder is
    removed and ``path`` is left exactly as it was.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown store kind {kind!r}; known: {sorted(KINDS)}")
    path = check_output_path(path, overwrite, inputs, kind)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tmp = path.with_name(f"{path.name}.tmp-{uuid.uuid4().hex[:12]}")
    try:
        writer = StoreWriter(tmp, kind, dict(extra_specs or {}))  # inside: an interrupt here leaves no folder
        yield writer
        missing = sorted(set(KINDS[kind]) - writer.written)
        if missing:
            raise ValueError(f"a {kind!r} store needs arrays {missing}")
        record = build_record(kind, rig=rig, settings=settings, inputs=inputs, metadata=metadata,
                              complete=True, checksum=writer.checksum(), array_checksums=writer.array_checksums())
        writer.group.attrs[RECORD_KEY] = record
        _replace(tmp, path, overwrite)
    except OSError as exc:  # disk full, a folder that became read-only
        shutil.rmtree(tmp, ignore_errors=True)
        kept = f"; the existing {str(path)!r} is untouched" if path.exists() else ""
        raise StoreError(f"writing {str(path)!r} failed: {exc.strerror or exc}; nothing was written{kept}") from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _replace(tmp: Path, path: Path, overwrite: bool) -> None:
    if path.exists():
        if not overwrite:
            raise OutputExistsError(f"output {str(path)!r} appeared while writing; pass --overwrite to replace it")
        old = path.with_name(f"{path.name}{OLD_INFIX}{uuid.uuid4().hex[:12]}")
        path.rename(old)
        try:
            tmp.rename(path)
        except BaseException:
            old.rename(path)  # put the previous store back; the caller removes tmp
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(path)


def swap_into_place(new: str | Path, path: str | Path) -> None:
    """Put the complete store folder ``new`` at ``path``, replacing what is there: the old folder is
    renamed aside, ``new`` renamed onto ``path``, then the old one removed (put back if the second
    rename fails)."""
    _replace(Path(new), Path(path), overwrite=True)


@dataclass
class Store:
    """An opened, validated store (read-only)."""

    path: Path
    record: dict
    group: object
    verify_reads: bool = True

    @property
    def kind(self) -> str:
        return self.record["kind"]

    @property
    def id(self) -> str:
        return self.record["id"]

    @property
    def settings(self) -> dict:
        return self.record.get("settings") or {}

    @property
    def metadata(self) -> dict:
        return self.record.get("metadata") or {}

    @property
    def rig(self) -> dict | None:
        return self.record.get("rig")

    def has(self, name: str) -> bool:
        try:
            self.group[name]
        except KeyError:
            return False
        return True

    def array(self, name: str) -> np.ndarray:
        """Read array ``name`` fully into memory; with ``verify_reads`` (the default) check it against
        the checksum the record holds for it (stores written before per-array checksums have none)."""
        label = f"store {str(self.path)!r}"
        try:
            node = self.group[name]
        except KeyError as exc:
            raise StoreError(f"{label} has no array {name!r}") from exc
        data = _read_array(node, name, label)
        expected = (self.record.get("array_checksums") or {}).get(name) if self.verify_reads else None
        if expected is not None and "sha256:" + array_digest(name, data).hex() != expected:
            raise StoreError(f"{label} is damaged: array {name!r} does not match its recorded checksum (its values "
                             f"changed after the store was written); re-create the store, or pass --no-verify to "
                             f"read it anyway")
        return data

    def array_names(self) -> list[str]:
        import zarr

        return sorted(name for name, node in self.group.members(max_depth=None) if isinstance(node, zarr.Array))

    def reference(self) -> dict:
        """How an output store names this one among its ``inputs``."""
        return {"id": self.id, "kind": self.kind, "path": str(self.path), "checksum": self.record.get("checksum")}

    def array_digests(self) -> dict[str, bytes]:
        """The per-array digests of the arrays as they are on disk now (read without verification)."""
        label = f"store {str(self.path)!r}"
        return {name: array_digest(name, _read_array(self.group[name], name, label)) for name in self.array_names()}

    def compute_checksum(self) -> str:
        return combined_checksum(self.array_digests())


def _read_array(node, name: str, label: str) -> np.ndarray:
    """``node[...]``, or a :class:`StoreError` naming the array and its first unreadable chunk."""
    try:
        return np.asarray(node[...])
    except Exception as exc:  # zarr and its codecs raise many types for a damaged chunk
        text = str(exc) or type(exc).__name__
        chunk = _first_bad_chunk(node)
        where = f" at chunk {'/'.join(map(str, chunk))} (chunk grid index)" if chunk is not None else ""
        raise StoreError(f"{label} is damaged: reading array {name!r} failed{where}: {text[:200]}; re-create the "
                         f"store or copy it again from its source") from exc


def _first_bad_chunk(node) -> tuple[int, ...] | None:
    """The grid index of the first chunk of ``node`` that cannot be read (None if each reads alone)."""
    import itertools

    shape, chunks = node.shape, node.chunks
    grid = [range(-(-n // c)) if n else range(0) for n, c in zip(shape, chunks)]
    for index in itertools.product(*grid):
        region = tuple(slice(i * c, min((i + 1) * c, n)) for i, c, n in zip(index, chunks, shape))
        try:
            node[region]
        except Exception:
            return index
    return None


STALE_TEMPORARY_S = 3600.0
"""A ``.tmp-`` folder not modified for this long is left from an interrupted write (a killed
process), not one being written now: writes touch their folder far more often."""


def remove_stale_temporaries(path: str | Path) -> list[Path]:
    """Remove the ``<name>.tmp-<hex>`` folders of ``path`` older than :data:`STALE_TEMPORARY_S`
    (left by a process killed while writing this output); returns what was removed."""
    import time

    path = Path(path)
    removed = []
    if not path.parent.is_dir():
        return removed
    now = time.time()
    for other in path.parent.glob(f"{glob_escape(path.name)}.tmp-*"):
        try:
            stale = other.is_dir() and now - other.stat().st_mtime > STALE_TEMPORARY_S
        except OSError:
            continue
        if stale:
            shutil.rmtree(other, ignore_errors=True)
            removed.append(other)
    return removed


def leftovers(path: str | Path) -> list[tuple[Path, str]]:
    """Folders beside the store at ``path`` that interrupted writes of it left, with what each is:
    ``<name>.tmp-<hex>`` (a write that never finished, or one running now), ``<name>.old-<hex>``
    (the previous store of an interrupted ``--overwrite`` swap) and ``<name>.new`` (an interrupted
    ``capture --overwrite``, resumable)."""
    path = Path(path)
    found = []
    if not path.parent.is_dir():
        return found
    name = glob_escape(path.name)
    for other in sorted(path.parent.glob(f"{name}.tmp-*")):
        state = "complete, not renamed into place" if _is_complete_store(other) else "unfinished"
        found.append((other, f"temporary of an interrupted write ({state}); nothing reads it"))
    for other in sorted(path.parent.glob(f"{name}{OLD_INFIX}*")):
        found.append((other, "the previous store of an interrupted --overwrite swap"))
    staged = path.with_name(path.name + ".new")
    if staged.is_dir():
        if _is_complete_store(staged):
            found.append((staged, "a complete capture whose swap onto this store was interrupted; move it onto "
                                  "this store to keep it (capture says how)"))
        else:
            found.append((staged, "an interrupted capture --overwrite; 'capture ... --resume' continues it"))
    return [(p, why) for p, why in found if p.is_dir()]


def _interrupted_swap_hint(path: Path) -> str:
    """For a missing ``path``: how to recover the store an interrupted ``--overwrite`` left beside it.

    A process killed between the two renames of :func:`_replace` leaves the previous store as
    ``<path>.old-<hex>`` (and the new, complete one as ``<path>.tmp-<hex>``). Nothing is renamed
    here: a writer may be between its two renames at this very moment.
    """
    parent = path.parent
    if not parent.is_dir():
        return ""
    olds = sorted(p for p in parent.glob(f"{glob_escape(path.name)}{OLD_INFIX}*") if p.is_dir())
    if not olds:
        return ""
    old = max(olds, key=lambda p: p.stat().st_ctime)  # a rename updates ctime: the newest swap
    hint = (f", but {str(old)!r} is left from an interrupted --overwrite (the previous store); "
            f"recover it with: mv {shlex.quote(str(old))} {shlex.quote(str(path))}")
    for tmp in sorted(parent.glob(f"{glob_escape(path.name)}.tmp-*")):
        if _is_complete_store(tmp):
            hint += (f" (or keep the new, complete store instead: "
                     f"mv {shlex.quote(str(tmp))} {shlex.quote(str(path))})")
            break
    return hint


def _is_complete_store(path: Path) -> bool:
    try:
        record = json.loads((path / "zarr.json").read_text())["attributes"][RECORD_KEY]
        return record.get("complete") is True and record.get("checksum") is not None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


def open_store(path: str | Path, kind: str | tuple[str, ...] | None = None, *, verify: bool = False,
               allow_partial: bool = False) -> Store:
    """Open and validate a store; every failure is a :class:`StoreError` that says which and why.

    Parameters
    ----------
    kind
        Expected kind(s); ``None`` accepts any.
    verify
        Also re-read every array and compare the content checksum (slow for big stores).
    allow_partial
        Accept a store whose record says ``complete: false`` (a partial capture).
    """
    import zarr

    path = Path(path)
    want = (kind,) if isinstance(kind, str) else kind
    label = f"store {str(path)!r}"
    if not path.exists():
        raise StoreError(f"{label} does not exist{_interrupted_swap_hint(path)}")
    if not path.is_dir():
        raise StoreError(f"{label} is not a zarr store folder")
    if not (path / "zarr.json").exists():
        raise StoreError(f"{label} is a folder but not an nlospipe store (it holds no zarr.json)")
    try:
        group = zarr.open_group(str(path), mode="r")
        record = dict(group.attrs).get(RECORD_KEY)
    except Exception as exc:  # zarr raises several types for unreadable metadata
        raise StoreError(f"{label} is damaged or not a zarr 3 store: {exc}") from exc
    if not isinstance(record, dict) or "kind" not in record:
        raise StoreError(f"{label} is not an nlospipe store (no '{RECORD_KEY}' record)")
    version = record.get("schema_version")
    if not isinstance(version, int):
        raise StoreError(f"{label} is damaged: its record has no integer schema_version")
    if version > SCHEMA_VERSION:
        raise StoreError(f"{label} uses schema version {version}, newer than this nlospipe reads "
                         f"({SCHEMA_VERSION}); upgrade nlospipe")
    if record["kind"] not in KINDS:
        raise StoreError(f"{label} has unknown kind {record['kind']!r}")
    if want is not None and record["kind"] not in want:
        raise StoreError(f"{label} is a {record['kind']!r} store, but a {' or '.join(repr(k) for k in want)} "
                         f"store is needed here")
    if not record.get("complete", False) and not allow_partial:
        raise StoreError(f"{label} is partial (its write did not finish); "
                         f"resume or re-create it")
    store = Store(path, record, group, _VERIFY_READS[0])
    for name, spec in KINDS[record["kind"]].items():
        try:
            node = group[name]
        except KeyError:
            raise StoreError(f"{label} is damaged: required array {name!r} is missing") from None
        if not isinstance(node, zarr.Array):
            raise StoreError(f"{label} is damaged: {name!r} is not an array")
        if len(node.shape) != len(spec.axes):
            raise StoreError(f"{label} is damaged: array {name!r} has {len(node.shape)} axes, expected "
                             f"{len(spec.axes)} {spec.axes}")
        if np.dtype(node.dtype) != np.dtype(spec.dtype):
            raise StoreError(f"{label} is damaged: array {name!r} has dtype {node.dtype}, expected {spec.dtype}")
    if verify and (record.get("complete", False) or record.get("checksum") is not None):
        # a partial store written in place has no checksum until it is complete
        # (nlospipe.stores.inplace); there is nothing to compare against
        actual = store.compute_checksum()
        if actual != record.get("checksum"):
            raise StoreError(f"{label} is damaged: content checksum {actual[:19]}... does not match the "
                             f"recorded {str(record.get('checksum'))[:19]}...")
    return store
