"""Fault injection and fuzzing over stores, rig files and arguments: every command, every damaged
input, no traceback, no output left half-written, nothing existing lost (issue 11).

A run passes when the command exits 0 or with a one-line ``error:`` (exit 1) or a usage error
(exit 2), raises nothing through the CLI runner, and leaves no output and no ``.tmp-`` folder
behind when it fails. Example counts are small to keep CI fast; hypothesis's database keeps any
failure it found for the next run.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from cli_runner import SMALL_RIG, invoke
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nlospipe.stores.store import RECORD_KEY

RIG = SMALL_RIG


def assert_clean(result, out: Path | None = None):
    """No traceback, a known exit status, and on failure no output and no temporary beside it."""
    assert result.exception is None or isinstance(result.exception, SystemExit), result.output
    assert "Traceback" not in result.output
    assert result.exit_code in (0, 1, 2), (result.exit_code, result.output)
    if result.exit_code == 1:
        assert "error:" in result.text or "interrupted" in result.text, result.text
    if out is not None and result.exit_code != 0:
        assert not out.exists(), result.output
        assert not list(out.parent.glob(out.name + ".tmp-*"))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    stores = {
        "capture": folder / "capture.zarr", "sweep": folder / "sweep.zarr", "calibration": folder / "cal.zarr",
        "transient": folder / "transient.zarr",
    }
    assert invoke("simulate", "capture", "--rig", RIG, "--frames", "2", "-o", stores["capture"]).exit_code == 0
    assert invoke("simulate", "calibration", "--rig", RIG, "--frames", "10", "-o", stores["sweep"]).exit_code == 0
    assert invoke("calibrate", stores["sweep"], "--rig", RIG, "-o", stores["calibration"]).exit_code == 0
    assert invoke("prefactor", stores["capture"], "--calibration", stores["calibration"],
                  "-o", stores["transient"]).exit_code == 0
    stores["volume"] = folder / "volume.zarr"
    assert invoke("reconstruct", stores["transient"], "-o", stores["volume"], "--max-iter", "2",
                  "--irl1-rounds", "1").exit_code == 0
    return folder, stores


def damage(store: Path, how: str, seed: int = 0) -> None:
    """One kind of damage a disk, a copy or a hand edit can do to a store."""
    rng = np.random.default_rng(seed)
    if how == "record":
        meta = store / "zarr.json"
        doc = json.loads(meta.read_text())
        record = doc["attributes"][RECORD_KEY]
        key = sorted(record)[int(rng.integers(len(record)))]
        record[key] = [None, 7, "x", {}, []][int(rng.integers(5))]
        meta.write_text(json.dumps(doc))
    elif how == "metadata-json":
        (store / "zarr.json").write_text("{not json")
    elif how == "chunk":
        chunks = sorted(p for p in store.rglob("*") if p.is_file() and p.name != "zarr.json")
        victim = chunks[int(rng.integers(len(chunks)))]
        data = bytearray(victim.read_bytes())
        if data:
            data[int(rng.integers(len(data)))] ^= 0xFF
        victim.write_bytes(bytes(data[: max(1, len(data) // 2)]))
    elif how == "values":
        group = zarr.open_group(str(store), mode="r+")
        names = sorted(n for n, node in group.members(max_depth=None) if isinstance(node, zarr.Array)
                       and node.dtype.kind == "f" and node.size)
        array = group[names[int(rng.integers(len(names)))]]
        array[...] = np.asarray(array[...]) * 2 + 1
    elif how == "array-gone":
        arrays = sorted(p.parent for p in store.rglob("zarr.json") if p.parent != store)
        shutil.rmtree(arrays[int(rng.integers(len(arrays)))])
    else:
        raise ValueError(how)


DAMAGES = ("record", "metadata-json", "chunk", "values", "array-gone")


def commands(stores: dict, damaged: str, path: Path, out: Path) -> list[tuple]:
    """Every command that reads a store of the damaged kind, with ``path`` in its place."""
    s = dict(stores) | {damaged: path}
    return {
        "capture": [("prefactor", s["capture"], "--calibration", s["calibration"], "-o", out),
                    ("reconstruct", s["capture"], "--calibration", s["calibration"], "-o", out, "--max-iter", "1",
                     "--irl1-rounds", "1")],
        "sweep": [("calibrate", s["sweep"], "--rig", RIG, "-o", out)],
        "calibration": [("prefactor", s["capture"], "--calibration", s["calibration"], "-o", out)],
        "transient": [("reconstruct", s["transient"], "-o", out, "--max-iter", "1", "--irl1-rounds", "1"),
                      ("export", "tal", s["transient"], "-o", out.with_suffix(".hdf5")),
                      ("simulate", "capture", "--from-transient", s["transient"], "--rig", RIG, "-o", out)],
        "volume": [("render", s["volume"], "-o", out),
                   ("evaluate", s["volume"], "--truth", s["capture"])],
    }[damaged] + [("info", path)]


@pytest.mark.parametrize("kind", ["capture", "sweep", "calibration", "transient", "volume"])
@pytest.mark.parametrize("how", DAMAGES)
def test_every_command_on_a_damaged_store_fails_cleanly(base, tmp_path, kind, how):
    folder, stores = base
    copy = tmp_path / f"damaged-{kind}.zarr"
    shutil.copytree(stores[kind], copy)
    damage(copy, how)
    before = {p: p.stat().st_mtime for p in stores.values()}
    for args in commands(stores, kind, copy, tmp_path / "out.zarr"):
        result = invoke(*args)
        writes_a_store = args[0] in ("prefactor", "reconstruct", "calibrate", "simulate")
        assert_clean(result, tmp_path / "out.zarr" if writes_a_store else None)
        shutil.rmtree(tmp_path / "out.zarr", ignore_errors=True)
    assert {p: p.stat().st_mtime for p in stores.values()} == before      # the good stores are untouched


RIG_KEYS = [line.split("=")[0].strip() for line in RIG.read_text().splitlines()
            if "=" in line and not line.lstrip().startswith("#")]
SPECIAL = st.sampled_from([float("nan"), float("inf"), float("-inf")])
VALUES = st.one_of(st.integers(-5, 500), st.floats(-1e3, 1e3), SPECIAL,
                   st.sampled_from(['"x"', "[]", "[1, 2]", "true", '"../nowhere.npz"', "[0.0, 0.0, 0.0]"]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(RIG_KEYS), value=VALUES, drop=st.booleans())
def test_a_mutated_rig_file_is_accepted_or_refused_cleanly(tmp_path_factory, key, value, drop):
    folder = tmp_path_factory.mktemp("rig")
    lines = []
    for line in RIG.read_text().replace('"../correlation/', f'"{RIG.parent.parent / "correlation"}/').splitlines():
        if "=" in line and line.split("=")[0].strip() == key:
            if drop:
                continue
            text = value if isinstance(value, str) else repr(value)   # TOML spells nan and inf alike
            line = f"{key} = {text}"
        lines.append(line)
    rig = folder / "rig.toml"
    rig.write_text("\n".join(lines) + "\n")
    out = folder / "cal.zarr"
    assert_clean(invoke("simulate", "correlation", "--rig", rig, "-o", out), out)


NUMBER = st.one_of(st.integers(-3, 10**6), st.floats(-1e6, 1e6), SPECIAL,
                   st.sampled_from(["", "abc", "1e999", "-0", "0x10"]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flag=st.sampled_from(["--voxel-size", "--pixel-bin", "--max-memory", "--prune", "--tv", "--l1", "--max-iter",
                             "--irl1-rounds", "--whiten", "--time-blur", "--depth-substeps", "--coarse-to-fine",
                             "--facet-iter"]),
       value=NUMBER)
def test_reconstruct_arguments_are_accepted_or_refused_cleanly(base, flag, value):
    folder, stores = base
    out = folder / "fuzz-volume.zarr"
    shutil.rmtree(out, ignore_errors=True)
    args = ["reconstruct", stores["transient"], "-o", out, "--max-iter", "1", "--irl1-rounds", "1", flag, str(value)]
    if flag in ("--max-iter", "--irl1-rounds", "--facet-iter") and isinstance(value, int) and value > 3:
        return   # valid, and as slow as asked
    if flag == "--voxel-size" and isinstance(value, (int, float)) and 0 < value < 0.02:
        return   # valid but tens of millions of voxels: refused by memory, covered by test_cli_messages
    assert_clean(invoke(*args), out)
    shutil.rmtree(out, ignore_errors=True)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flag=st.sampled_from(["--threshold", "--relative"]), value=NUMBER)
def test_render_and_evaluate_detection_arguments_are_accepted_or_refused_cleanly(base, flag, value):
    folder, stores = base
    out = folder / "fuzz-figures"
    shutil.rmtree(out, ignore_errors=True)
    assert_clean(invoke("render", stores["volume"], "-o", out, flag, str(value)))
    assert_clean(invoke("evaluate", stores["volume"], "--truth", stores["capture"], flag, str(value)))
