"""Inputs changed or damaged after they were written are refused by the stages that read them, with a
message that names the array and no traceback; ``--no-verify`` reads changed values anyway."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr
from cli_runner import SMALL_RIG, invoke

from nlospipe.stores.store import open_store, set_read_verification

RIG = SMALL_RIG


@pytest.fixture(autouse=True)
def verification_back_on():
    yield
    set_read_verification(True)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    folder = tmp_path_factory.mktemp("damaged")
    capture, sweep, calibration = folder / "c.zarr", folder / "s.zarr", folder / "cal.zarr"
    assert invoke("simulate", "capture", "--rig", RIG, "--frames", "4", "-o", capture).exit_code == 0
    assert invoke("simulate", "calibration", "--rig", RIG, "--frames", "20", "-o", sweep).exit_code == 0
    assert invoke("calibrate", sweep, "--rig", RIG, "-o", calibration).exit_code == 0
    return folder, capture, calibration


def copy_of(store: Path, folder: Path, name: str) -> Path:
    import shutil

    target = folder / name
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(store, target)
    return target


def change(store: Path, name: str, how) -> None:
    array = zarr.open_group(str(store), mode="r+")[name]
    array[...] = how(np.asarray(array[...]))


@pytest.mark.parametrize("how", [lambda a: 2 * a, np.zeros_like, lambda a: np.where(a == a.flat[7], np.nan, a)],
                         ids=["doubled", "zeroed", "nan"])
def test_changed_measurements_are_refused_by_prefactor_and_reconstruct(stores, tmp_path, how):
    folder, capture, calibration = stores
    changed = copy_of(capture, tmp_path, "changed.zarr")
    change(changed, "measurements", how)
    for args in (("prefactor", changed, "--calibration", calibration, "-o", tmp_path / "t.zarr"),
                 ("reconstruct", changed, "--calibration", calibration, "-o", tmp_path / "v.zarr")):
        result = invoke(*args)
        assert result.exit_code == 1, result.output
        assert "array 'measurements' does not match its recorded checksum" in result.text
        assert "--no-verify" in result.text and "Traceback" not in result.output
    assert not (tmp_path / "t.zarr").exists() and not (tmp_path / "v.zarr").exists()


def test_no_verify_reads_changed_values(stores, tmp_path):
    folder, capture, calibration = stores
    changed = copy_of(capture, tmp_path, "changed.zarr")
    change(changed, "measurements", lambda a: 2 * a)
    result = invoke("prefactor", changed, "--calibration", calibration, "-o", tmp_path / "t.zarr", "--no-verify")
    assert result.exit_code == 0, result.output


def test_a_changed_calibration_is_refused_naming_its_array(stores, tmp_path):
    folder, capture, calibration = stores
    changed = copy_of(calibration, tmp_path, "cal-changed.zarr")
    change(changed, "correlation", lambda a: a * 1.01)
    result = invoke("reconstruct", capture, "--calibration", changed, "-o", tmp_path / "v.zarr")
    assert result.exit_code == 1 and "array 'correlation' does not match" in result.text


def test_a_truncated_chunk_names_the_array(stores, tmp_path):
    folder, capture, calibration = stores
    damaged = copy_of(capture, tmp_path, "truncated.zarr")
    chunk = next(p for p in sorted((damaged / "measurements").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(chunk.read_bytes()[:20])
    for args in (("prefactor", damaged, "--calibration", calibration, "-o", tmp_path / "t.zarr"),
                 ("reconstruct", damaged, "--calibration", calibration, "-o", tmp_path / "v.zarr"),
                 ("info", damaged)):
        result = invoke(*args)
        assert result.exit_code == 1, result.output
        assert "measurements" in result.text and "damaged" in result.text and "Traceback" not in result.output


def test_stores_record_a_checksum_per_array_that_matches(stores):
    folder, capture, calibration = stores
    store = open_store(capture, verify=True)
    sums = store.record["array_checksums"]
    assert set(sums) == set(store.array_names())
    for name in sums:
        store.array(name)          # every array passes its own check


@pytest.mark.parametrize("command", ["simulate-capture", "calibrate", "prefactor", "reconstruct"])
def test_an_unwritable_output_folder_is_refused_before_any_work(stores, command):
    """Regression (issue 11): a read-only output folder was a traceback, for reconstruct after the solve.
    /proc cannot hold new files even for root, which the permission bits of a test folder cannot show."""
    folder, capture, calibration = stores
    out = "/proc/nlospipe-test/out.zarr"
    args = {"simulate-capture": ("simulate", "capture", "--rig", RIG, "-o", out),
            "calibrate": ("calibrate", folder / "s.zarr", "--rig", RIG, "-o", out),
            "prefactor": ("prefactor", capture, "--calibration", calibration, "-o", out),
            "reconstruct": ("reconstruct", capture, "--calibration", calibration, "-o", out)}[command]
    result = invoke(*args)
    assert result.exit_code == 1, result.output
    assert "cannot be written" in result.text and "Traceback" not in result.output
    assert "operator P" not in result.text          # refused before the model was built


def test_disk_full_while_writing_leaves_the_old_output_and_says_so(stores, tmp_path, monkeypatch):
    import errno

    from nlospipe.stores import store as store_module

    folder, capture, calibration = stores
    out = tmp_path / "t.zarr"
    assert invoke("prefactor", capture, "--calibration", calibration, "-o", out).exit_code == 0
    old_id = open_store(out).id

    def full(self, name, data, chunks=None):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(store_module.StoreWriter, "put", full)
    result = invoke("prefactor", capture, "--calibration", calibration, "-o", out, "--overwrite")
    assert result.exit_code == 1 and "No space left on device" in result.text
    assert "nothing was written" in result.text and "untouched" in result.text and "Traceback" not in result.output
    assert open_store(out).id == old_id and sorted(p.name for p in tmp_path.iterdir()) == ["t.zarr"]


def test_an_all_zero_correlation_is_refused_by_name(stores, tmp_path):
    """A calibration whose C is all zero (read with --no-verify here; calibrate itself refuses to
    write one) gives a message, not prefactor's zero transient or reconstruct's traceback."""
    folder, capture, calibration = stores
    zero = copy_of(calibration, tmp_path, "zero.zarr")
    change(zero, "correlation", np.zeros_like)
    for args in (("prefactor", capture, "--calibration", zero, "-o", tmp_path / "t.zarr"),
                 ("reconstruct", capture, "--calibration", zero, "-o", tmp_path / "v.zarr", "--max-iter", "2")):
        result = invoke(*args, "--no-verify")
        assert result.exit_code == 1, result.output
        assert "has an all-zero C" in result.text and "Traceback" not in result.output
    assert not (tmp_path / "t.zarr").exists() and not (tmp_path / "v.zarr").exists()
