"""Stores written in place: partial stores, commit, finalize, reopen, locks, checksums."""

from __future__ import annotations

import os

import numpy as np
import pytest

from nlospipe.errors import OutputExistsError, StoreError
from nlospipe.stores.inplace import DONE, Planned, create_in_place, reopen_in_place
from nlospipe.stores.store import create_store, open_store

F, H, W, P = 5, 3, 4, 2


def make(path, overwrite=False):
    planned = {name: Planned((H, W, F, P), 2) for name in ("measurements", "variance", "saturated")}
    static = {"valid": np.ones((H, W), bool), "frequencies_mhz": np.arange(F) + 10.0, "phases_deg": [0.0, 90.0]}
    return create_in_place(path, "capture", rig=None, settings={"frames": 3}, metadata={"note": "test"},
                           planned=planned, static=static, progress_axis="frequency", progress_length=F,
                           overwrite=overwrite)


def slice_data(f):
    rng = np.random.default_rng(f)
    return rng.normal(size=(H, W, P)), rng.random((H, W, P)), rng.random((H, W, P)) > 0.5


def write(writer, f):
    m, v, s = slice_data(f)
    for name, data in (("measurements", m), ("variance", v), ("saturated", s)):
        writer.write(name, (slice(None), slice(None), f), data)
    writer.commit(f)


def test_partial_store_is_valid_and_reported(tmp_path):
    path = tmp_path / "c.zarr"
    writer = make(path)
    write(writer, 0)
    write(writer, 3)
    assert path.is_dir() and not list(tmp_path.glob("*.tmp-*"))
    assert (tmp_path / "c.zarr.lock").read_text() == str(os.getpid())
    with pytest.raises(StoreError, match="is partial"):
        open_store(path, "capture")
    store = open_store(path, "capture", allow_partial=True, verify=True)    # no checksum to compare yet
    assert store.record["complete"] is False and store.record["checksum"] is None
    assert store.array(DONE).tolist() == [True, False, False, True, False]
    assert store.metadata["progress"] == {"array": "done", "axis": "frequency", "total": F}
    assert store.group["measurements"].chunks == (H, W, 1, P)
    assert np.all(store.array("measurements")[:, :, 1] == 0)                 # unwritten slices read as fill
    writer.close()
    assert not (tmp_path / "c.zarr.lock").exists()


def test_finalize_gives_the_checksum_create_store_would(tmp_path):
    writer = make(tmp_path / "a.zarr")
    with pytest.raises(StoreError, match="5 of 5 frequency slices are not written"):
        writer.finalize()
    for f in range(F):
        write(writer, f)
    store = writer.finalize(extra="x")
    writer.close()
    assert store.record["complete"] is True and store.metadata["extra"] == "x"
    open_store(tmp_path / "a.zarr", "capture", verify=True)
    with create_store(tmp_path / "b.zarr", "capture", rig=None, settings={}) as out:    # same arrays at once
        m = np.stack([slice_data(f)[0] for f in range(F)], axis=2)
        v = np.stack([slice_data(f)[1] for f in range(F)], axis=2)
        s = np.stack([slice_data(f)[2] for f in range(F)], axis=2)
        out.put("measurements", m)
        out.put("variance", v)
        out.put("saturated", s)
        out.put("valid", np.ones((H, W), bool))
        out.put("frequencies_mhz", np.arange(F) + 10.0)
        out.put("phases_deg", [0.0, 90.0])
    reference = open_store(tmp_path / "b.zarr")
    assert np.array_equal(reference.array("measurements"), store.array("measurements").astype(np.float32))
    assert store.record["checksum"] == store.compute_checksum()


def test_tampered_complete_store_fails_verify(tmp_path):
    writer = make(tmp_path / "a.zarr")
    for f in range(F):
        write(writer, f)
    writer.finalize()
    writer.close()
    import zarr

    zarr.open_group(str(tmp_path / "a.zarr"), mode="r+")["measurements"][0, 0, 0, 0] = 99.0
    with pytest.raises(StoreError, match="content checksum"):
        open_store(tmp_path / "a.zarr", verify=True)


def test_reopen_continues_a_partial_store(tmp_path):
    path = tmp_path / "c.zarr"
    writer = make(path)
    write(writer, 1)
    writer.close()
    writer = reopen_in_place(path, "capture")
    assert writer.done().tolist() == [False, True, False, False, False]
    for f in (0, 2, 3, 4):
        write(writer, f)
    writer.finalize()
    writer.close()
    with pytest.raises(OutputExistsError, match="already complete"):
        reopen_in_place(path, "capture")


def test_one_writer_at_a_time_and_stale_locks(tmp_path):
    path = tmp_path / "c.zarr"
    writer = make(path)
    (tmp_path / "c.zarr.lock").write_text("1")                 # pid 1 (init) is alive: someone else's lock
    with pytest.raises(StoreError, match="being written by another process"):
        reopen_in_place(path, "capture")
    (tmp_path / "c.zarr.lock").write_text("999999999")          # no such process: stale, taken over
    reopen_in_place(path, "capture").close()
    writer.close()


def test_existing_output_and_overwrite(tmp_path):
    path = tmp_path / "c.zarr"
    make(path).close()
    with pytest.raises(OutputExistsError, match="already exists"):
        make(path)
    writer = make(path, overwrite=True)
    assert not writer.done().any()
    writer.close()


def test_store_not_written_in_place_cannot_be_resumed(tmp_path):
    import zarr

    path = tmp_path / "c.zarr"
    with create_store(path, "calibration", rig=None, settings={}) as out:
        out.put("correlation", np.zeros((2, 3)))
        out.put("frequencies_mhz", [10.0])
        out.put("phases_deg", [0.0, 90.0])
        out.put("time_ns", [1.0, 2.0, 3.0])
    group = zarr.open_group(str(path), mode="r+")
    group.attrs["nlospipe"] = dict(group.attrs["nlospipe"]) | {"complete": False}
    with pytest.raises(StoreError, match="was not written in place"):
        reopen_in_place(path, "calibration")


def test_missing_required_array_is_refused(tmp_path):
    with pytest.raises(ValueError, match="needs arrays"):
        create_in_place(tmp_path / "x.zarr", "capture", rig=None, settings={}, metadata=None, planned={}, static={},
                        progress_axis="frequency", progress_length=2)
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "x.zarr.lock").exists()
