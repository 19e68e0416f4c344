"""Stores: round trip of every kind, provenance record, atomic writes, and every open_store error."""

from __future__ import annotations

import datetime as dt
import json
import shlex
import shutil
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
import zarr

import nlospipe
from nlospipe.errors import OutputExistsError, StoreError
from nlospipe.stores.schema import KINDS, SCHEMA_VERSION, TRUTH_ARRAYS
from nlospipe.stores.store import check_output_path, create_store, open_store

SIZES = (4, 3, 5, 2)


def example_arrays(kind: str, seed: int = 0) -> dict[str, np.ndarray]:
    """One array per required name of ``kind``, in its schema dtype, with distinct random content."""
    rng = np.random.default_rng([seed, len(kind)])
    arrays = {}
    for name, spec in KINDS[kind].items():
        shape = SIZES[: len(spec.axes)]
        dtype = np.dtype(spec.dtype)
        if dtype.kind == "b":
            data = rng.random(shape) < 0.5
        elif dtype.kind in "iu":
            data = rng.integers(-1000, 1000, shape).astype(dtype)
        else:
            data = rng.normal(size=shape).astype(dtype)
        arrays[name] = data
    return arrays


def write(path, kind, arrays=None, *, inputs=(), overwrite=False, settings=None, chunks=None):
    arrays = example_arrays(kind) if arrays is None else arrays
    with create_store(path, kind, rig={"name": "test"}, settings=settings or {"alpha": 0.5, "steps": 3},
                      inputs=inputs, metadata={"note": "x", "vector": np.arange(3)}, overwrite=overwrite) as out:
        for name, data in arrays.items():
            out.put(name, data, chunks=(chunks or {}).get(name))
    return arrays


def siblings(path):
    """Names in the folder of ``path`` other than ``path`` itself (tmp / old leftovers)."""
    return sorted(p.name for p in path.parent.iterdir() if p.name != path.name)


def edit_record(path, **changes):
    """Change keys of the on-disk provenance record by editing zarr.json directly."""
    meta_file = path / "zarr.json"
    meta = json.loads(meta_file.read_text())
    meta["attributes"]["nlospipe"].update(changes)
    meta_file.write_text(json.dumps(meta))


# --- round trip and provenance ------------------------------------------------------------------

@pytest.mark.parametrize("kind", sorted(KINDS))
def test_round_trip_of_every_kind(tmp_path, kind):
    path = tmp_path / f"{kind}.zarr"
    arrays = write(path, kind)
    store = open_store(path, kind, verify=True)
    assert store.kind == kind
    assert store.array_names() == sorted(arrays)
    for name, data in arrays.items():
        got = store.array(name)
        assert got.dtype == np.dtype(KINDS[kind][name].dtype)
        np.testing.assert_array_equal(got, data)
        attrs = dict(store.group[name].attrs)
        assert attrs["axes"] == list(KINDS[kind][name].axes)
        assert attrs["units"] == KINDS[kind][name].units
    assert siblings(path) == []                         # no .tmp- folder left behind


def test_record_holds_the_provenance(tmp_path):
    source = tmp_path / "cal.zarr"
    write(source, "calibration")
    source_store = open_store(source, "calibration")
    before = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    out = tmp_path / "transient.zarr"
    write(out, "transient", inputs=[source_store], settings={"method": "exact", "lam": [1, 2]})
    after = dt.datetime.now(dt.timezone.utc)
    rec = open_store(out, "transient").record
    assert rec["kind"] == "transient"
    assert rec["schema_version"] == SCHEMA_VERSION
    assert uuid.UUID(rec["id"]).version == 4
    created = dt.datetime.fromisoformat(rec["created"])
    assert created.tzinfo is not None and before <= created <= after
    assert rec["package_version"] == nlospipe.__version__
    assert rec["complete"] is True
    assert rec["settings"] == {"method": "exact", "lam": [1, 2]}
    assert rec["rig"] == {"name": "test"}
    assert rec["metadata"] == {"note": "x", "vector": [0, 1, 2]}     # numpy made JSON
    assert rec["inputs"] == [{"id": source_store.id, "kind": "calibration", "path": str(source),
                              "checksum": source_store.record["checksum"]}]
    assert rec["checksum"].startswith("sha256:") and len(rec["checksum"]) == 7 + 64
    assert rec["checksum"] == open_store(out).compute_checksum()


def test_command_is_recorded_shell_quoted(tmp_path, monkeypatch):
    argv = ["/usr/local/bin/nlospipe", "simulate", "capture", "--rig", "my rigs/paper's.toml", "-o", "a;b.zarr"]
    monkeypatch.setattr(sys, "argv", argv)
    write(tmp_path / "v.zarr", "volume")
    command = open_store(tmp_path / "v.zarr").record["command"]
    assert command == "nlospipe simulate capture --rig 'my rigs/paper'\"'\"'s.toml' -o 'a;b.zarr'"
    assert shlex.split(command) == ["nlospipe", *argv[1:]]          # pastes back into a shell unchanged
    # python -m nlospipe (what batch's workers run) is recorded as the command a user would type
    monkeypatch.setattr(sys, "argv", ["/opt/app/nlospipe/__main__.py", "render", "v.zarr", "-o", "figs"])
    write(tmp_path / "w.zarr", "volume")
    assert open_store(tmp_path / "w.zarr").record["command"] == "nlospipe render v.zarr -o figs"


def test_every_store_gets_a_new_id_and_content_checksum_depends_on_content(tmp_path):
    write(tmp_path / "a.zarr", "volume")
    write(tmp_path / "b.zarr", "volume")
    arrays = example_arrays("volume")
    arrays["objective"] = arrays["objective"] + 1.0
    write(tmp_path / "c.zarr", "volume", arrays)
    a, b, c = (open_store(tmp_path / f"{n}.zarr").record for n in "abc")
    assert a["id"] != b["id"]
    assert a["checksum"] == b["checksum"] != c["checksum"]


def test_put_converts_to_the_schema_dtype_and_checks_axes(tmp_path):
    path = tmp_path / "cal.zarr"
    with create_store(path, "calibration", rig=None, settings={}) as out:
        out.put("correlation", np.ones((2, 3), dtype=np.float64))      # stored as float32
        out.put("frequencies_mhz", [10, 20])                             # list of ints -> float64
        out.put("phases_deg", [0.0, 90.0])
        out.put("time_ns", np.arange(3.0))
        with pytest.raises(ValueError, match="must have 2 axes"):
            out.put("correlation", np.ones(3))
        with pytest.raises(ValueError, match="no spec"):
            out.put("not_in_schema", np.ones(3))
    store = open_store(path, "calibration")
    assert store.array("correlation").dtype == np.float32
    np.testing.assert_array_equal(store.array("frequencies_mhz"), [10.0, 20.0])


def test_truth_arrays_go_into_a_subgroup(tmp_path):
    path = tmp_path / "t.zarr"
    depth = np.array([[1.0, np.nan], [2.0, 3.0]], np.float32)
    with create_store(path, "transient", rig=None, settings={}) as out:
        for name, data in example_arrays("transient").items():
            out.put(name, data)
        out.put("truth/depth_m", depth)
    store = open_store(path, "transient", verify=True)
    assert "truth/depth_m" in store.array_names()
    assert store.has("truth/depth_m") and not store.has("truth/albedo")
    np.testing.assert_array_equal(store.array("truth/depth_m"), depth)     # NaN survives
    assert dict(store.group["truth/depth_m"].attrs)["units"] == TRUTH_ARRAYS["truth/depth_m"].units
    with pytest.raises(StoreError, match="has no array 'truth/albedo'"):
        store.array("truth/albedo")


def test_unknown_kind_is_refused_before_writing(tmp_path):
    with pytest.raises(ValueError, match="unknown store kind 'bogus'"):
        with create_store(tmp_path / "x.zarr", "bogus", rig=None, settings={}):
            pass
    assert list(tmp_path.iterdir()) == []


# --- atomic writes ------------------------------------------------------------------------------

class Boom(Exception):
    pass


def test_exception_inside_the_block_leaves_nothing(tmp_path):
    path = tmp_path / "out.zarr"
    with pytest.raises(Boom):
        with create_store(path, "calibration", rig=None, settings={}) as out:
            for name, data in example_arrays("calibration").items():
                out.put(name, data)
            assert out.tmp_path.exists() and not path.exists()      # written aside, not onto path
            raise Boom
    assert list(tmp_path.iterdir()) == []


def test_exception_with_overwrite_leaves_the_existing_store_untouched(tmp_path):
    path = tmp_path / "out.zarr"
    old_arrays = write(path, "calibration")
    old = open_store(path).record
    with pytest.raises(Boom):
        with create_store(path, "calibration", rig=None, settings={}, overwrite=True) as out:
            for name, data in example_arrays("calibration", seed=1).items():
                out.put(name, data)
            raise Boom
    assert siblings(path) == []
    store = open_store(path, "calibration", verify=True)
    assert store.record == old
    for name, data in old_arrays.items():
        np.testing.assert_array_equal(store.array(name), data)


def test_keyboard_interrupt_also_cleans_up(tmp_path):
    path = tmp_path / "out.zarr"
    with pytest.raises(KeyboardInterrupt):
        with create_store(path, "volume", rig=None, settings={}) as out:
            out.put("objective", np.ones(3))
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_an_interrupt_while_the_temporary_folder_is_laid_out_leaves_nothing(tmp_path, monkeypatch):
    """SIGTERM or Ctrl-C while zarr creates the temporary folder (before any array): no
    ``.tmp-`` folder is left beside the output (a walkthrough found 13 MB ones, now and then)."""
    import nlospipe.stores.store as store_module

    real_init = store_module.StoreWriter.__init__

    def init_then_stop(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(store_module.StoreWriter, "__init__", init_then_stop)
    with pytest.raises(KeyboardInterrupt):
        with create_store(tmp_path / "out.zarr", "calibration", rig=None, settings={}):
            pass
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_only_after_completion(tmp_path):
    path = tmp_path / "out.zarr"
    write(path, "calibration")
    old_id = open_store(path).id
    new_arrays = write(path, "calibration", example_arrays("calibration", seed=7), overwrite=True)
    store = open_store(path, "calibration", verify=True)
    assert store.id != old_id
    np.testing.assert_array_equal(store.array("correlation"), new_arrays["correlation"])
    assert siblings(path) == []                          # neither .tmp- nor .old- left


def test_interrupt_between_the_two_renames_of_overwrite_puts_the_old_store_back(tmp_path, monkeypatch):
    path = tmp_path / "out.zarr"
    write(path, "calibration")
    old = open_store(path).record
    real_rename = Path.rename

    def rename(self, target):
        if ".tmp-" in self.name:                         # the second rename: new store onto path
            raise KeyboardInterrupt
        return real_rename(self, target)

    monkeypatch.setattr(Path, "rename", rename)
    with pytest.raises(KeyboardInterrupt):
        write(path, "calibration", example_arrays("calibration", seed=7), overwrite=True)
    monkeypatch.undo()
    assert open_store(path, verify=True).record == old
    assert siblings(path) == []


def test_open_after_a_kill_between_the_two_renames_names_the_old_store(tmp_path):
    path = tmp_path / "out.zarr"
    write(path, "calibration")
    write(tmp_path / "new.zarr", "calibration", example_arrays("calibration", seed=7))
    old, new = tmp_path / "out.zarr.old-0123456789ab", tmp_path / "out.zarr.tmp-ba9876543210"
    path.rename(old)                                     # the state a kill -9 between the renames leaves
    (tmp_path / "new.zarr").rename(new)
    with pytest.raises(StoreError) as info:
        open_store(path)
    message = str(info.value)
    assert message.startswith(f"store {str(path)!r} does not exist, but {str(old)!r} is left from an interrupted "
                              f"--overwrite (the previous store); recover it with: mv {old} {path}")
    assert f"mv {new} {path}" in message
    assert sorted(p.name for p in tmp_path.iterdir()) == [old.name, new.name]    # open renames nothing


def test_open_missing_path_without_leftovers_gives_no_hint(tmp_path):
    (tmp_path / "other.zarr.old-0123456789ab").mkdir()
    with pytest.raises(StoreError, match=r"does not exist$"):
        open_store(tmp_path / "nope.zarr")


def test_existing_output_without_overwrite_fails_before_anything_is_written(tmp_path):
    path = tmp_path / "out.zarr"
    write(path, "calibration")
    old = open_store(path).record
    entered = False
    with pytest.raises(OutputExistsError, match="already exists; pass --overwrite"):
        with create_store(path, "calibration", rig=None, settings={}):
            entered = True
    assert not entered
    assert siblings(path) == []
    assert open_store(path, verify=True).record == old
    with pytest.raises(OutputExistsError):
        check_output_path(path, overwrite=False)
    assert check_output_path(path, overwrite=True) == path


def test_output_path_that_is_a_file_is_refused_even_with_overwrite(tmp_path):
    path = tmp_path / "out.zarr"
    path.write_text("precious")
    with pytest.raises(StoreError, match="not a store folder"):
        with create_store(path, "volume", rig=None, settings={}, overwrite=True):
            pass
    assert path.read_text() == "precious"


def test_overwrite_refuses_a_folder_that_is_not_a_store(tmp_path):
    """--overwrite replaces a store, never an ordinary folder: its files stay where they are."""
    folder = tmp_path / "mydata"
    (folder / "sub").mkdir(parents=True)
    (folder / "notes.txt").write_text("precious")
    (folder / "sub" / "more.txt").write_text("precious too")
    with pytest.raises(StoreError, match="not an nlospipe store; --overwrite would delete"):
        with create_store(folder, "volume", rig=None, settings={}, overwrite=True):
            pass
    assert (folder / "notes.txt").read_text() == "precious"
    assert (folder / "sub" / "more.txt").read_text() == "precious too"
    other_zarr = tmp_path / "foreign.zarr"  # a zarr group that nlospipe did not write
    zarr.open_group(str(other_zarr), mode="w").attrs["owner"] = "someone else"
    with pytest.raises(StoreError, match="not an nlospipe store"):
        check_output_path(other_zarr, overwrite=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert check_output_path(empty, overwrite=True) == empty
    store = tmp_path / "out.zarr"
    write(store, "calibration")
    assert check_output_path(store, overwrite=True) == store  # a store of ours is replaced as before


def test_overwrite_refuses_a_store_of_another_kind(tmp_path):
    """A capture at a path a volume used to have (a typo in -o) is not replaced by --overwrite:
    refused before any work, naming both kinds, and the capture is untouched. A store of the
    same kind, and a partial one, are replaced as before."""
    path = tmp_path / "capture.zarr"
    write(path, "capture")
    old = open_store(path).record
    with pytest.raises(StoreError, match="holds a capture store, and this command writes a volume store"):
        check_output_path(path, overwrite=True, kind="volume")
    entered = False
    with pytest.raises(StoreError, match="replaces a store of the same kind only"):
        with create_store(path, "volume", rig=None, settings={}, overwrite=True):
            entered = True
    assert not entered
    assert open_store(path, verify=True).record == old
    with pytest.raises(StoreError, match="holds a capture store"):  # without --overwrite too: no false hint
        check_output_path(path, overwrite=False, kind="volume")
    assert check_output_path(path, overwrite=True, kind="capture") == path
    assert check_output_path(path, overwrite=True) == path  # no kind given: the caller checks it later
    write(path, "capture", overwrite=True)
    edit_record(path, complete=False)
    with pytest.raises(StoreError, match="holds a capture store"):
        check_output_path(path, overwrite=True, kind="transient")


def test_the_input_cannot_be_the_output(tmp_path, monkeypatch):
    """Writing onto a command's own input would destroy it: refused before anything is done, with
    or without --overwrite, whether the input is given as a store or a path, relative, through a
    link or with '..' in it."""
    path = tmp_path / "in.zarr"
    write(path, "calibration")
    old = open_store(path).record
    (tmp_path / "sub").mkdir()
    (tmp_path / "link.zarr").symlink_to(path)
    monkeypatch.chdir(tmp_path / "sub")
    for overwrite in (False, True):
        with pytest.raises(StoreError, match="is this command's input"):
            check_output_path(path, overwrite, [tmp_path / "other.zarr", path])
        for output in (Path("../in.zarr"), tmp_path / "link.zarr", tmp_path / "sub" / ".." / "in.zarr"):
            with pytest.raises(StoreError, match="is this command's input"):
                with create_store(output, "volume", rig=None, settings={}, inputs=[open_store(path)],
                                  overwrite=overwrite):
                    pass
    assert open_store(path, verify=True).record == old


def test_missing_required_array_at_exit_raises_and_leaves_nothing(tmp_path):
    path = tmp_path / "out.zarr"
    arrays = example_arrays("capture")
    del arrays["valid"], arrays["phases_deg"]
    with pytest.raises(ValueError, match=r"a 'capture' store needs arrays \['phases_deg', 'valid'\]"):
        write(path, "capture", arrays)
    assert list(tmp_path.iterdir()) == []


def test_non_json_settings_fail_and_leave_nothing(tmp_path):
    path = tmp_path / "out.zarr"
    with pytest.raises(TypeError):
        write(path, "volume", settings={"bad": object()})
    assert list(tmp_path.iterdir()) == []


# --- open_store errors ---------------------------------------------------------------------------

@pytest.fixture
def store_path(tmp_path):
    path = tmp_path / "cal.zarr"
    write(path, "calibration", chunks={"correlation": (2, 3)})
    return path


def test_open_missing_path(tmp_path):
    with pytest.raises(StoreError, match="does not exist"):
        open_store(tmp_path / "nope.zarr")


def test_open_a_file(tmp_path):
    path = tmp_path / "file.zarr"
    path.write_text("hello")
    with pytest.raises(StoreError, match="is not a zarr store folder"):
        open_store(path)


def test_open_an_empty_folder(tmp_path):
    """A folder without zarr.json (an empty one, a folder of figures) is named as not a store, not
    as a damaged one."""
    (tmp_path / "empty.zarr").mkdir()
    with pytest.raises(StoreError, match="is a folder but not an nlospipe store"):
        open_store(tmp_path / "empty.zarr")


def test_open_garbage_zarr_json(tmp_path):
    path = tmp_path / "garbage.zarr"
    path.mkdir()
    (path / "zarr.json").write_text("{this is not json")
    with pytest.raises(StoreError, match="is damaged or not a zarr 3 store"):
        open_store(path)


def test_open_plain_zarr_group_without_record(tmp_path):
    path = tmp_path / "plain.zarr"
    group = zarr.open_group(str(path), mode="w")
    group.attrs["something"] = 1
    group.create_array("correlation", shape=(2, 2), dtype="float32")
    with pytest.raises(StoreError, match="is not an nlospipe store \\(no 'nlospipe' record\\)"):
        open_store(path)


def test_open_wrong_kind_names_both_kinds(store_path):
    with pytest.raises(StoreError) as info:
        open_store(store_path, "capture")
    assert "is a 'calibration' store, but a 'capture' store is needed" in str(info.value)
    with pytest.raises(StoreError, match="but a 'volume' or 'transient' store"):
        open_store(store_path, ("volume", "transient"))
    assert open_store(store_path, ("volume", "calibration")).kind == "calibration"


def test_open_newer_schema_version(store_path):
    edit_record(store_path, schema_version=SCHEMA_VERSION + 1)
    with pytest.raises(StoreError, match=f"schema version {SCHEMA_VERSION + 1}, newer than this nlospipe reads"):
        open_store(store_path)


def test_open_record_without_integer_schema_version(store_path):
    edit_record(store_path, schema_version="1")
    with pytest.raises(StoreError, match="no integer schema_version"):
        open_store(store_path)


def test_open_unknown_kind_in_record(store_path):
    edit_record(store_path, kind="hologram")
    with pytest.raises(StoreError, match="unknown kind 'hologram'"):
        open_store(store_path)


def test_open_partial_store_only_with_allow_partial(store_path):
    edit_record(store_path, complete=False)
    with pytest.raises(StoreError, match="is partial"):
        open_store(store_path, "calibration")
    store = open_store(store_path, "calibration", allow_partial=True)
    assert store.record["complete"] is False


def test_open_with_a_required_array_deleted(store_path):
    shutil.rmtree(store_path / "time_ns")
    with pytest.raises(StoreError, match="damaged: required array 'time_ns' is missing"):
        open_store(store_path)


def test_open_with_wrong_dtype(store_path):
    group = zarr.open_group(str(store_path), mode="r+")
    group.create_array("time_ns", shape=(2,), dtype="int32", overwrite=True)
    with pytest.raises(StoreError, match="array 'time_ns' has dtype int32, expected float64"):
        open_store(store_path)


def test_open_with_wrong_number_of_axes(store_path):
    group = zarr.open_group(str(store_path), mode="r+")
    group.create_array("correlation", shape=(4, 3, 5), dtype="float32", overwrite=True)
    with pytest.raises(StoreError, match="array 'correlation' has 3 axes, expected 2"):
        open_store(store_path)


def test_open_with_a_group_where_an_array_belongs(store_path):
    shutil.rmtree(store_path / "time_ns")
    zarr.open_group(str(store_path), mode="r+").create_group("time_ns")
    with pytest.raises(StoreError, match="'time_ns' is not an array"):
        open_store(store_path)


def test_checksum_mismatch_after_changing_one_chunk(store_path):
    assert open_store(store_path, verify=True)                      # intact store verifies
    array = zarr.open_array(str(store_path / "correlation"), mode="r+")
    assert array.shape == (4, 3) and array.chunks == (2, 3)
    original = array[2:4, :].copy()
    array[2:4, :] = original + 1.0                                     # one chunk of two
    open_store(store_path)                                              # structure is still fine
    with pytest.raises(StoreError, match="content checksum .* does not match the recorded"):
        open_store(store_path, verify=True)
    array[2:4, :] = original                                            # restoring the bytes restores the match
    open_store(store_path, verify=True)


def test_checksum_mismatch_when_an_extra_array_is_added(store_path):
    zarr.open_group(str(store_path), mode="r+").create_array("extra", shape=(2,), dtype="float64")
    with pytest.raises(StoreError, match="does not match"):
        open_store(store_path, verify=True)


def test_unreadable_chunk_is_reported_as_damage(store_path):
    chunk_files = [p for p in (store_path / "correlation").rglob("*") if p.is_file() and p.name != "zarr.json"]
    assert chunk_files
    chunk_files[0].write_bytes(b"\x00garbage")
    with pytest.raises(StoreError, match="damaged"):
        open_store(store_path, verify=True)


def test_leftovers_are_named_and_stale_temporaries_removed_by_the_next_write(tmp_path):
    """Regression (issue 11 item 7): .tmp-<hex> folders of a killed write were never mentioned or removed."""
    import os
    import time

    from nlospipe.stores.store import leftovers

    out = tmp_path / "t.zarr"
    stale, young = tmp_path / "t.zarr.tmp-aaaaaaaaaaaa", tmp_path / "t.zarr.tmp-bbbbbbbbbbbb"
    stale.mkdir()
    young.mkdir()
    old = time.time() - 7200
    os.utime(stale, (old, old))
    assert [p for p, _ in leftovers(out)] == [stale, young]
    with create_store(out, "calibration", rig=None, settings={}) as w:
        w.put("correlation", np.zeros((2, 3), np.float32))
        w.put("frequencies_mhz", np.ones(1))
        w.put("phases_deg", np.zeros(2))
        w.put("time_ns", np.arange(3.0))
    assert not stale.exists() and young.exists()      # a young one may belong to a running write
    assert [p for p, _ in leftovers(out)] == [young]
