"""reconstruct, render and evaluate end to end on the small rig, with the error for each bad input."""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nlospipe.cli import app
from nlospipe.forward.facets import FACET_SAMPLES
from nlospipe.stores.store import open_store

ROOT = Path(__file__).resolve().parents[2]
SMALL = str(ROOT / "calib" / "rigs" / "small.toml")
PAPER = str(ROOT / "calib" / "rigs" / "paper.toml")
FAST = ["--max-iter", "15", "--irl1-rounds", "2"]

runner = CliRunner()


def run(*args):
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, re.sub(r"\s+", " ", result.output)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recon")
    paths = {"transient": folder / "transient.zarr", "tilted": folder / "tilted.zarr",
             "capture": folder / "capture.zarr", "calib": folder / "calib.zarr",
             "paper_calib": folder / "paper-calib.zarr"}
    assert run("simulate", "transient", "--rig", SMALL, "--scene", "letters", "-o", paths["transient"])[0] == 0
    assert run("simulate", "transient", "--rig", SMALL, "--scene", "tilted", "-o", paths["tilted"])[0] == 0
    assert run("simulate", "capture", "--rig", SMALL, "--scene", "letters", "--frames", "4",
               "-o", paths["capture"])[0] == 0
    assert run("simulate", "correlation", "--rig", SMALL, "-o", paths["calib"])[0] == 0
    assert run("simulate", "correlation", "--rig", PAPER, "-o", paths["paper_calib"])[0] == 0
    return folder, paths


def test_reconstruct_render_evaluate_from_a_transient(stores):
    folder, paths = stores
    volume = folder / "volume-t.zarr"
    code, out = run("reconstruct", paths["transient"], "-o", volume, *FAST)
    assert code == 0, out
    store = open_store(volume, "volume", verify=True)
    assert store.array("volume").shape == (10, 8, 8)
    assert store.record["inputs"][0]["id"] == open_store(paths["transient"]).id
    assert len(store.array("objective")) == len(store.array("seconds")) > 0
    figures = folder / "figures-t"
    code, out = run("render", volume, "-o", figures)
    assert code == 0, out
    for name in ("depth_peak.tif", "depth_expected.tif", "albedo.tif", "depth_peak.png", "albedo.png", "surface.ply"):
        assert (figures / name).stat().st_size > 0
    import tifffile

    depth = tifffile.imread(figures / "depth_peak.tif")
    assert depth.dtype == np.float32 and depth.shape == (8, 8)
    code, out = run("evaluate", volume, "--truth", paths["transient"], "--json")
    assert code == 0, out
    metrics = json.loads(out)
    for key in ("depth_median_m", "depth_p90_m", "within_5cm", "within_15cm", "recall", "false_positive_rate",
                "edge_error_m", "albedo_rel_error"):
        assert key in metrics


def test_a_tilted_board_comes_out_at_the_right_depth(stores):
    """Noise-free data on the small rig (10 cm voxels): the board's columns within one voxel."""
    folder, paths = stores
    volume = folder / "volume-tilted.zarr"
    assert run("reconstruct", paths["tilted"], "-o", volume)[0] == 0
    code, out = run("evaluate", volume, "--truth", paths["tilted"], "--json")
    metrics = json.loads(out)
    assert metrics["depth_median_m"] <= 0.05
    assert metrics["within_15cm"] >= 0.9


def test_reconstruct_a_capture_with_its_calibration(stores):
    folder, paths = stores
    volume = folder / "volume-c.zarr"
    code, out = run("reconstruct", paths["capture"], "--calibration", paths["calib"], "-o", volume, *FAST)
    assert code == 0, out
    store = open_store(volume, "volume")
    assert [ref["kind"] for ref in store.record["inputs"]] == ["capture", "calibration"]
    assert np.all(np.isfinite(store.array("volume")))


@pytest.mark.parametrize("solver", ["admm", "nnls"])
def test_procedural_operator_gives_the_same_volume_as_the_sparse_one(stores, solver):
    """Both forms of P, and their column norms (exact for both; the procedural ones were a
    Hutchinson estimate that set NNLS's step 400 times too short), give one volume."""
    folder, paths = stores
    a, b = folder / f"v-sparse-{solver}.zarr", folder / f"v-proc-{solver}.zarr"
    common = ("--solver", solver, "--max-iter", "5" if solver == "admm" else "40", "--irl1-rounds", "1")
    assert run("reconstruct", paths["transient"], "-o", a, *common)[0] == 0
    assert run("reconstruct", paths["transient"], "-o", b, "--operator", "procedural", *common)[0] == 0
    va, vb = open_store(a).array("volume"), open_store(b).array("volume")
    np.testing.assert_allclose(vb, va, atol=1e-4 * np.abs(va).max())
    assert open_store(b).metadata["operator_norm"] == pytest.approx(open_store(a).metadata["operator_norm"], rel=1e-3)


def test_a_capture_without_calibration_is_refused(stores):
    folder, paths = stores
    code, out = run("reconstruct", paths["capture"], "-o", folder / "x.zarr")
    assert code == 1 and "--calibration" in out
    assert not (folder / "x.zarr").exists()


def test_a_transient_with_a_calibration_is_refused(stores):
    folder, paths = stores
    code, out = run("reconstruct", paths["transient"], "--calibration", paths["calib"], "-o", folder / "x.zarr")
    assert code == 1 and "pre-factored" in out


def test_wrong_store_kind_is_named(stores):
    folder, paths = stores
    code, out = run("reconstruct", paths["calib"], "-o", folder / "x.zarr")
    assert code == 1 and "'calibration' store" in out
    code, out = run("render", paths["capture"], "-o", folder / "f")
    assert code == 1 and "'capture' store" in out and "'volume'" in out


def test_a_calibration_of_another_rig_is_refused(stores, tmp_path):
    folder, paths = stores
    code, out = run("reconstruct", paths["capture"], "--calibration", paths["paper_calib"], "-o", folder / "x.zarr")
    assert code == 1 and "mismatched rig" in out
    # another sensor setting (ADC depth) only: its C has another gain, so the albedo would be wrong
    other = tmp_path / "adc14.toml"
    text = Path(SMALL).read_text()
    assert "adc_bits = 12" in text
    other.write_text(text.replace("adc_bits = 12", "adc_bits = 14").replace(
        '"../correlation/', f'"{Path(SMALL).parent.parent / "correlation"}/'))
    capture = tmp_path / "c14.zarr"
    assert run("simulate", "capture", "--rig", other, "--scene", "letters", "--frames", "2", "-o", capture)[0] == 0
    for command in (("reconstruct", capture, "--calibration", paths["calib"], "-o", tmp_path / "v.zarr"),
                    ("prefactor", capture, "--calibration", paths["calib"], "-o", tmp_path / "t.zarr")):
        code, out = run(*command)
        assert code == 1 and "differ in [sensor] adc_bits: 14 against 12" in out, (command[0], out)


def test_memory_limit_suggests_the_procedural_operator(stores):
    folder, paths = stores
    code, out = run("reconstruct", paths["transient"], "-o", folder / "x.zarr", "--max-memory", "0.0001")
    assert code == 1 and "procedural" in out and "GB" in out


def test_the_memory_limit_counts_what_the_chosen_solver_holds(stores):
    """A transient's P with its row weights: NNLS holds 1.5 times the matrix (one pass, no
    transpose) and ADMM 2.5 (P^T and the one-pass power method's indices), so a limit between the
    two builds for one and is refused for the other."""
    from nlospipe.errors import NlosError
    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    folder, paths = stores
    matrix_gb = load_problem(paths["transient"], None, ReconstructSettings(solver="nnls")).info["operator"][
        "estimated_bytes"] / 1e9
    between = 2.0 * matrix_gb
    settings = ReconstructSettings(solver="nnls", max_memory_gb=between, orientation="off")
    problem = load_problem(paths["transient"], None, settings)
    assert problem.info["operator"]["nnz"] > 0
    # and the solve indeed never forms P's transpose
    from nlospipe.forward.operator import SparseTransport
    from nlospipe.reconstruction.problem import solve_problem
    from nlospipe.solvers.linop import Compose

    ops = problem.data_op._folded()[0] if isinstance(problem.data_op, Compose) else [problem.data_op]
    (transport,) = [op for op in ops if isinstance(op, SparseTransport)]
    solve_problem(problem, settings)
    assert transport._matrix_t is None
    with pytest.raises(NlosError, match="above --max-memory"):
        load_problem(paths["transient"], None, ReconstructSettings(solver="admm", max_memory_gb=between))


def test_existing_outputs_are_kept(stores):
    folder, paths = stores
    volume = folder / "volume-keep.zarr"
    assert run("reconstruct", paths["transient"], "-o", volume, "--max-iter", "3", "--irl1-rounds", "1")[0] == 0
    before = open_store(volume).id
    code, out = run("reconstruct", paths["transient"], "-o", volume)
    assert code == 1 and "already exists" in out
    assert open_store(volume).id == before
    figures = folder / "figures-keep"
    assert run("render", volume, "-o", figures)[0] == 0
    code, out = run("render", volume, "-o", figures)
    assert code == 1 and "--overwrite" in out


def test_outputs_that_would_destroy_data_are_refused(stores, tmp_path):
    """A command never writes onto its own input, --overwrite never empties an ordinary folder, and
    render never writes its figures into a store; in each case the data stay as they were."""
    folder, paths = stores
    before = open_store(paths["transient"]).id
    for extra in ([], ["--overwrite"]):
        code, out = run("reconstruct", paths["transient"], "-o", paths["transient"], *extra)
        assert code == 1 and "is this command's input" in out
    assert open_store(paths["transient"], verify=True).id == before
    mine = tmp_path / "mydata"
    mine.mkdir()
    (mine / "notes.txt").write_text("precious")
    code, out = run("reconstruct", paths["transient"], "-o", mine, "--overwrite", "--max-iter", "3")
    assert code == 1 and "not an nlospipe store" in out
    assert (mine / "notes.txt").read_text() == "precious"
    capture = open_store(paths["capture"]).record  # --overwrite onto another kind of store: a typo in -o
    code, out = run("reconstruct", paths["transient"], "-o", paths["capture"], "--overwrite", "--max-iter", "3")
    assert code == 1 and "holds a capture store, and this command writes a volume store" in out
    code, out = run("simulate", "transient", "--rig", SMALL, "--scene", "letters", "-o", paths["capture"],
                    "--overwrite")
    assert code == 1 and "holds a capture store, and this command writes a transient store" in out
    assert open_store(paths["capture"], verify=True).record == capture
    volume = tmp_path / "volume.zarr"
    assert run("reconstruct", paths["transient"], "-o", volume, "--max-iter", "3", "--irl1-rounds", "1")[0] == 0
    code, out = run("render", volume, "-o", paths["transient"], "--overwrite")
    assert code == 1 and "is an nlospipe store" in out
    assert open_store(paths["transient"], verify=True).id == before


def test_an_interrupted_render_leaves_the_output_folder_as_it_was(stores, tmp_path, monkeypatch):
    """render writes into a hidden folder and moves the files in at the end: stopped half-way, it
    leaves nothing behind, and a plain rerun then works."""
    import nlospipe.stages.render as render_module

    folder, paths = stores
    volume = tmp_path / "volume.zarr"
    assert run("reconstruct", paths["transient"], "-o", volume, "--max-iter", "3", "--irl1-rounds", "1")[0] == 0
    real_ply = render_module.write_ply

    def interrupted(*args, **kwargs):
        real_ply(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(render_module, "write_ply", interrupted)
    figures = tmp_path / "figures"
    code, _ = run("render", volume, "-o", figures)
    assert code != 0
    assert not figures.exists() and [p.name for p in tmp_path.iterdir()] == ["volume.zarr"]
    monkeypatch.setattr(render_module, "write_ply", real_ply)
    assert run("render", volume, "-o", figures)[0] == 0
    assert sorted(p.name for p in figures.iterdir()) == sorted(render_module.FILES)
    # an output folder on another filesystem than its parent (a link into /dev/shm): staged inside it
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK):
        elsewhere = Path(tempfile.mkdtemp(dir=shm))
        try:
            (tmp_path / "link").symlink_to(elsewhere)
            code, out = run("render", volume, "-o", tmp_path / "link")
            assert code == 0, out
            assert sorted(p.name for p in elsewhere.iterdir()) == sorted(render_module.FILES)
        finally:
            shutil.rmtree(elsewhere, ignore_errors=True)


def test_an_interrupted_render_overwrite_keeps_every_old_figure(stores, tmp_path, monkeypatch):
    """Ctrl-C while --overwrite moves the new figures in: the folder holds the old figures, every
    one byte for byte, and no hidden folder (a walkthrough found three old and six new files)."""
    import nlospipe.stages.render as render_module

    folder, paths = stores
    volume = tmp_path / "volume.zarr"
    assert run("reconstruct", paths["transient"], "-o", volume, "--max-iter", "3", "--irl1-rounds", "1")[0] == 0
    figures = tmp_path / "figures"
    assert run("render", volume, "-o", figures, "--threshold", "0.05")[0] == 0
    before = {p.relative_to(figures): p.read_bytes() for p in figures.rglob("*") if p.is_file()}
    real_rename = Path.rename
    calls = []

    def rename_then_stop(self, target):
        calls.append(self)
        if len(calls) == len(render_module.FILES) + 4:  # the old ones set aside, four new ones moved in
            raise KeyboardInterrupt
        return real_rename(self, target)

    monkeypatch.setattr(Path, "rename", rename_then_stop)
    code, _ = run("render", volume, "-o", figures, "--overwrite", "--threshold", "0.2")
    monkeypatch.setattr(Path, "rename", real_rename)
    assert code == 130 and len(calls) > len(render_module.FILES) + 4
    after = {p.relative_to(figures): p.read_bytes() for p in figures.rglob("*") if p.is_file()}
    assert after == before
    assert sorted(p.name for p in figures.iterdir()) == sorted(render_module.FILES)


def test_a_ctrl_c_during_the_swap_waits_until_one_whole_set_is_in_place(stores, tmp_path, monkeypatch):
    """Ctrl-C while the figures are renamed in is held back to the end of the renames: the folder
    then holds every new figure and no hidden folder, and the command still stops with 130."""
    import signal

    import nlospipe.stages.render as render_module

    folder, paths = stores
    volume = tmp_path / "volume.zarr"
    assert run("reconstruct", paths["transient"], "-o", volume, "--max-iter", "3", "--irl1-rounds", "1")[0] == 0
    figures, fresh = tmp_path / "figures", tmp_path / "fresh"
    assert run("render", volume, "-o", figures, "--threshold", "0.05")[0] == 0
    assert run("render", volume, "-o", fresh, "--threshold", "0.2")[0] == 0
    import tifffile

    before = tifffile.imread(figures / "depth_peak.tif")  # at 0.05: more columns than at 0.2
    real_rename = Path.rename

    def rename_with_ctrl_c(self, target):
        if self.parent.name.startswith(".render-") and Path(target).parent == figures:  # a new figure moving in
            signal.raise_signal(signal.SIGINT)  # pending: blocked until the swap is over
        return real_rename(self, target)

    monkeypatch.setattr(Path, "rename", rename_with_ctrl_c)
    code, _ = run("render", volume, "-o", figures, "--overwrite", "--threshold", "0.2")
    monkeypatch.setattr(Path, "rename", real_rename)
    assert code == 130
    assert sorted(p.name for p in figures.iterdir()) == sorted(render_module.FILES)
    for name in ("depth_peak.tif", "confidence.tif", "albedo.tif"):  # the new set, as a plain render writes it
        np.testing.assert_array_equal(tifffile.imread(figures / name), tifffile.imread(fresh / name), err_msg=name)
    assert not np.array_equal(np.isfinite(before), np.isfinite(tifffile.imread(figures / "depth_peak.tif")))


class _Notes:
    """A progress sink that keeps the notes."""

    def __init__(self):
        self.lines = []

    def note(self, line):
        self.lines.append(line)

    def task(self, *args, **kwargs):
        from nlospipe.progress import QUIET

        return QUIET.task(*args, **kwargs)


def _edited_transient(source_path, path, edit):
    """A copy of a transient store whose ``transient`` array is ``edit(array)`` (a new, valid store)."""
    from nlospipe.stores.schema import OPTIONAL_ARRAYS
    from nlospipe.stores.store import create_store

    source = open_store(source_path)
    transient = edit(source.array("transient").copy())
    with create_store(path, "transient", rig=source.rig, settings=source.settings, metadata=source.metadata,
                      extra_specs=OPTIONAL_ARRAYS["transient"]) as out:
        for name in source.array_names():
            out.put(name, transient if name == "transient" else source.array(name))
    return path


def _depth_maps_agree(a, b, settings, overlap=1.0):
    """The two problems' volumes detect the same columns (at least ``overlap`` of their union in
    common) at the same depths (within 1 cm where both detect)."""
    from nlospipe.reconstruction.problem import solve_problem
    from nlospipe.reconstruction.surface import surface_maps

    maps = [surface_maps(solve_problem(p, settings)[1].volume, p.grid, 0.1) for p in (a, b)]
    assert maps[0].detected.any()
    both = maps[0].detected & maps[1].detected
    assert both.sum() >= overlap * (maps[0].detected | maps[1].detected).sum(), (
        both.sum(), (maps[0].detected | maps[1].detected).sum())
    np.testing.assert_allclose(maps[1].peak_depth_m[both], maps[0].peak_depth_m[both], atol=0.01)


def test_a_hot_sample_is_left_out_of_the_fit(stores, tmp_path):
    """One transient sample a million times the object's light (a hot pixel) is named in a note and
    left out of the signal level and the fit: the data support and the depth map are those of the
    clean transient. Before, the support followed it and the volume came out empty."""
    from dataclasses import replace

    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    folder, paths = stores

    def heat(transient):  # the brightest pixel, at the bin inside the lit window where it holds least light
        hot_pixel = int(np.argmax(transient.sum(axis=1)))
        lit = np.flatnonzero(transient.max(axis=0) > 0)
        transient[hot_pixel, int(lit[0] + np.argmin(transient[hot_pixel, lit[0]:lit[-1] + 1]))] = 1e6 * transient.max()
        return transient

    hot = _edited_transient(paths["transient"], tmp_path / "hot.zarr", heat)
    settings = replace(ReconstructSettings(), data_support="on", max_memory_gb=2.0)
    notes = _Notes()
    clean_problem = load_problem(paths["transient"], None, settings)
    hot_problem = load_problem(hot, None, settings, progress=notes)
    assert hot_problem.info["outlier_samples"] >= 1 and "outlier_samples" not in clean_problem.info
    assert any("hot pixels" in line for line in notes.lines)
    assert hot_problem.info["data_support_voxels"] == clean_problem.info["data_support_voxels"] > 0
    _depth_maps_agree(clean_problem, hot_problem, settings)


def test_scattered_nan_samples_are_left_out_one_by_one(stores, tmp_path):
    """NaN in 1 % of a transient's samples: only those samples are left out (each pixel used to be
    dropped whole for one NaN, so all but a few went and the volume was garbage); a pixel that is
    mostly NaN is still left out whole."""
    from dataclasses import replace

    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    folder, paths = stores
    rng = np.random.default_rng(3)

    def spoil(transient):
        transient[rng.random(transient.shape) < 0.01] = np.nan
        transient[0, : int(0.6 * transient.shape[1])] = np.inf
        return transient

    spoilt = _edited_transient(paths["transient"], tmp_path / "nan.zarr", spoil)
    settings = replace(ReconstructSettings(), max_memory_gb=2.0)
    notes = _Notes()
    problem = load_problem(spoilt, None, settings, progress=notes)
    assert problem.info["masked_pixels"] == 1 and problem.info["nonfinite_samples"] > 0
    assert any("are NaN or infinite" in line for line in notes.lines)
    assert np.all(np.isfinite(problem.data))
    _depth_maps_agree(load_problem(paths["transient"], None, settings), problem, settings, overlap=0.75)


def test_a_constant_background_is_measured_and_subtracted(stores, tmp_path):
    """A floor of 1 % of the peak in every sample (ambient light, dark counts) is measured in the bins
    no path from the box reaches and subtracted: support and depth map as without it. Before, the
    data support kept every voxel and the solve fitted the floor (on boards: 0.29 recall, 26 s)."""
    from dataclasses import replace

    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    folder, paths = stores
    floored = _edited_transient(paths["transient"], tmp_path / "floor.zarr",
                                lambda transient: transient + 0.01 * transient.max())
    settings = replace(ReconstructSettings(), data_support="on", max_memory_gb=2.0)
    clean, problem = (load_problem(path, None, settings) for path in (paths["transient"], floored))
    assert "background" not in clean.info and problem.info["background"] > 0
    assert problem.info["data_support_voxels"] == clean.info["data_support_voxels"]
    _depth_maps_agree(clean, problem, settings)


def test_evaluate_warns_when_the_truth_is_not_the_volumes_input(stores, tmp_path):
    """Scoring a volume against the truth of another scene on the same rig warned of nothing; now
    evaluate follows the volume's recorded inputs (through a pre-factored transient to its
    capture, for instance) and warns when the truth is not among them."""
    from nlospipe.stages.evaluate import evaluate

    folder, paths = stores
    volume = tmp_path / "v.zarr"
    assert run("reconstruct", paths["transient"], "-o", volume, "--max-iter", "3", "--irl1-rounds", "1")[0] == 0
    assert evaluate(volume, paths["transient"])["truth_is_the_input"] is True
    assert evaluate(volume, paths["tilted"])["truth_is_the_input"] is False
    code, out = run("evaluate", volume, "--truth", paths["tilted"])
    assert code == 0 and "was not reconstructed from" in out
    assert "was not reconstructed from" not in run("evaluate", volume, "--truth", paths["transient"])[1]
    prefactored, joint = tmp_path / "t.zarr", tmp_path / "vp.zarr"
    assert run("prefactor", paths["capture"], "--calibration", paths["calib"], "-o", prefactored)[0] == 0
    assert run("reconstruct", prefactored, "-o", joint, "--max-iter", "3", "--irl1-rounds", "1")[0] == 0
    assert evaluate(joint, paths["capture"])["truth_is_the_input"] is True  # two generations back


def test_bad_options_are_named(stores):
    """ReconstructSettings refuses them (the Python API refuses the same); the message names the flag and the limit."""
    folder, paths = stores
    for args, words in ((("--kernel", "cubic"), "--kernel: 'cubic' is not one of 'linear', 'gaussian'"),
                        (("--operator", "dense"), "--operator: 'dense' is not one of 'sparse', 'procedural'"),
                        (("--voxel-size", "5"), "--voxel-size: 5.0 m is out of range (must be <= 1.0 m)"),
                        (("--voxel-size", "0.0001"), "--voxel-size: 0.0001 m is out of range (must be >= 0.001 m)"),
                        (("--max-memory", "0"), "--max-memory: 0.0 GB is out of range (must be > 0.0 GB)"),
                        (("--max-memory", "inf"), "--max-memory: must be finite, got inf"),
                        (("--pixel-bin", "-1"), "--pixel-bin: -1 is out of range (must be >= 0; 0: auto)"),
                        (("--whiten", "nan"), "--whiten: must be finite, got nan"),
                        (("--prune", "1"), "--prune: 1.0 is out of range (must be < 1.0)"),
                        (("--coarse-to-fine", "9"),
                         "--coarse-to-fine: 9 is out of range (must be <= 8; 0: auto, 1: off)"),
                        (("--time-blur", "-1"), "--time-blur: -1.0 ns is out of range (must be >= 0.0 ns)"),
                        (("--depth-substeps", "9"), "--depth-substeps: 9 is out of range (must be <= 8; 0: auto)"),
                        (("--variant", "fast"), "--variant: 'fast' is not one of 'linearized', 'exact'")):
        code, out = run("reconstruct", paths["transient"], "-o", folder / "x.zarr", *args)
        assert code == 1 and words in out, out


def test_a_whiten_whose_prior_level_under_or_overflows_is_refused_before_any_volume(stores, tmp_path):
    """Regression (found by the fuzz test): --whiten 1e200 on a capture wrote a volume of NaN residual
    after 0 iterations, and on a pre-factored transient raised an OverflowError; 1e-200 silently
    meant no whitening. Both data terms now refuse it, naming the flag."""
    folder, paths = stores
    prefactored = tmp_path / "prefactored.zarr"
    assert run("prefactor", paths["capture"], "--calibration", paths["calib"], "-o", prefactored,
               "--method", "tikhonov")[0] == 0
    for source, extra in ((paths["capture"], ("--calibration", paths["calib"])), (prefactored, ())):
        for value, word in (("1e200", "inf"), ("1e-200", "is 0 in floating point")):
            code, out = run("reconstruct", source, *extra, "-o", tmp_path / "v.zarr", "--whiten", value,
                            "--max-iter", "1", "--irl1-rounds", "1")
            said = " ".join(out.split())
            assert code == 1 and "--whiten" in said and word in said and "Traceback" not in out, out
            assert not (tmp_path / "v.zarr").exists()


def test_evaluate_needs_ground_truth(stores):
    folder, paths = stores
    volume = folder / "volume-t.zarr"
    code, out = run("evaluate", volume, "--truth", paths["calib"])
    assert code == 1 and "'calibration' store" in out


def test_masked_pixels_of_a_transient_are_left_out(stores, tmp_path):
    """A transient store's ``masked`` pixels (prefactor could not recover them) do not enter the patches."""
    import shutil

    import zarr

    folder, paths = stores
    copy = tmp_path / "masked.zarr"
    shutil.copytree(paths["transient"], copy)
    group = zarr.open_group(str(copy), mode="r+")
    n = group["transient"].shape[0]
    mask = np.zeros(n, bool)
    mask[: n // 2] = True
    group.create_array("masked", data=mask)
    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    problem = load_problem(copy, None, ReconstructSettings())
    assert problem.info["masked_pixels"] == n // 2


def test_model_options_reach_the_volume_record(stores):
    folder, paths = stores
    volume = folder / "volume-options.zarr"
    code, out = run("reconstruct", paths["transient"], "-o", volume, "--time-blur", "1.0", "--prune", "0.0",
                    "--crop-time", "--whiten", "0.05", "--max-iter", "2", "--irl1-rounds", "1")
    assert code == 0, out
    model = open_store(volume).settings["model"]
    assert model["time_blur_fwhm_ns"] == 1.0 and model["prune"] == 0.0 and model["crop_time"] is True
    assert model["whiten"] == 0.05
    assert open_store(volume).metadata["model"]["time_blur_fwhm_ns"] == 1.0


def test_time_model_of_a_prefactored_transient(stores):
    """auto uses the i-step's stored time response; blur and none on request; errors name the problem."""
    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    folder, paths = stores
    prefactored = folder / "prefactored.zarr"
    code, out = run("prefactor", paths["capture"], "--calibration", paths["calib"], "-o", prefactored,
                    "--method", "tikhonov")
    assert code == 0, out
    assert load_problem(prefactored, None, ReconstructSettings()).info["time_model"] == "weighted"
    assert load_problem(prefactored, None, ReconstructSettings(whiten=0)).info["time_model"] == "response"
    assert load_problem(prefactored, None, ReconstructSettings(time_model="response")).info["time_model"] == "response"
    for model_name in ("weighted", "response", "blur"):   # a cropped time window keeps operator and data in step
        cropped = load_problem(prefactored, None, ReconstructSettings(time_model=model_name, crop_time=True))
        assert cropped.data_op.oshape == cropped.data.shape, model_name
    blurred = load_problem(prefactored, None, ReconstructSettings(time_blur_fwhm_ns=1.5)).info
    assert blurred["time_model"] == "blur" and blurred["time_blur_fwhm_ns"] == 1.5
    assert load_problem(prefactored, None, ReconstructSettings(time_model="none")).info["time_model"] == "none"
    # an exact transient: nothing to model, and no response to ask for
    assert load_problem(paths["transient"], None, ReconstructSettings()).info["time_model"] == "none"
    code, out = run("reconstruct", paths["transient"], "-o", folder / "x.zarr", "--time-model", "response")
    assert code == 1 and "holds no time response" in out and not (folder / "x.zarr").exists()
    code, out = run("reconstruct", paths["capture"], "--calibration", paths["calib"], "-o", folder / "x.zarr",
                    "--time-model", "blur")
    assert code == 1 and "applies to transient input only" in out
    code, out = run("reconstruct", prefactored, "-o", folder / "x.zarr", "--time-model", "sharp")
    assert code == 1 and "--time-model: 'sharp' is not one of 'auto', 'weighted', 'response', 'blur', 'none'" in out
    volume = folder / "volume-response.zarr"
    assert run("reconstruct", prefactored, "-o", volume, *FAST)[0] == 0
    assert open_store(volume).metadata["model"]["time_model"] == "weighted"
    # the rules for transients of light leave a recovered one alone: its quiet bins ring, so no
    # background is taken off; a NaN sample drops its pixel, since the metric mixes every bin
    carved = load_problem(prefactored, None, ReconstructSettings(data_support="on", max_memory_gb=2.0))
    assert "background" not in carved.info
    spoilt = _edited_transient(prefactored, folder / "prefactored-nan.zarr",
                               lambda transient: np.where(np.arange(transient.size).reshape(transient.shape) == 30,
                                                          np.nan, transient))
    problem = load_problem(spoilt, None, ReconstructSettings())
    assert problem.info["masked_pixels"] == 1 and "nonfinite_samples" not in problem.info


@pytest.mark.parametrize("rel_lambda", ["0.003", "0.1"])
def test_weighted_prefactored_problem_is_the_whitened_joint_one(stores, rel_lambda):
    """With Tikhonov's R and the metric (N + A A^T / delta)^+, ||L (A P v - i)|| is the whitened
    joint ||W (C P v - h)|| times sqrt(delta), for every v and whatever lambda the i-step used."""
    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem

    folder, paths = stores
    prefactored = folder / f"prefactored-{rel_lambda}.zarr"
    code, out = run("prefactor", paths["capture"], "--calibration", paths["calib"], "-o", prefactored,
                    "--method", "tikhonov", "--tikhonov-lambda", rel_lambda)
    assert code == 0, out
    settings = ReconstructSettings(prune=0.0)
    joint = load_problem(paths["capture"], paths["calib"], settings)
    pre = load_problem(prefactored, None, settings)
    delta = (settings.whiten * open_store(prefactored).metadata["correlation_norm"]) ** 2
    rng = np.random.default_rng(1)
    for _ in range(3):
        v = rng.random(joint.data_op.ishape).astype(np.float32)
        a, b = joint.data_op.forward(v).astype(np.float64), pre.data_op.forward(v).astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(b) ** 2, delta * np.linalg.norm(a) ** 2, rtol=1e-4)
        np.testing.assert_allclose(np.vdot(b, pre.data), delta * np.vdot(a, joint.data), rtol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(pre.data) ** 2, delta * np.linalg.norm(joint.data) ** 2, rtol=1e-3)


def test_render_refuses_a_negative_threshold_and_warns_when_nothing_is_detected(stores, tmp_path):
    folder, paths = stores
    volume = folder / "volume-detect.zarr"
    assert run("reconstruct", paths["transient"], "-o", volume, *FAST)[0] == 0
    code, out = run("render", volume, "-o", tmp_path / "a", "--threshold", "-1")
    assert code == 1 and "--threshold" in out
    code, out = run("render", volume, "-o", tmp_path / "b", "--threshold", "1e9")
    assert code == 0 and "0 columns detected" in out and "no column is detected" in out
    store = open_store(volume)
    convergence = store.metadata["convergence"]
    assert convergence["solver"] == "admm" and convergence["iterations"] == len(store.array("objective"))
    assert 0 < convergence["relative_residual"] < 1
    code, out = run("info", volume, "--quick")
    assert code == 0 and "convergence: admm" in out


def test_the_orientation_pass_on_request_is_recorded_and_shown(stores, tmp_path):
    """--orientation on (here on the small rig's exact transient, where auto leaves it off): the
    volume records the pass and the noise model, and info shows both; it is refused where facets
    cannot be built."""
    folder, paths = stores
    volume = tmp_path / "v.zarr"
    code, out = run("reconstruct", paths["tilted"], "-o", volume, "--solver", "nnls", "--orientation", "on",
                    "--noise-model", "poisson", "--max-iter", "10", "--facet-iter", "7", "--no-dome")
    assert code == 0, out
    assert "orientation pass:" in out and "voxels)" in out
    metadata = open_store(volume).metadata
    model_info = metadata["model"]
    assert model_info["noise_model"] == "poisson"
    record = model_info["orientation"]
    assert record["facet_samples"] == FACET_SAMPLES and model_info["operator"]["facet_nnz"] > 0
    # the solve on facets models the band around the first surface only, with its own iteration limit
    assert 0 < record["band_voxels"] < record["first_voxels"]
    assert record["first_solve"]["iterations"] <= 10 and metadata["convergence"]["iterations"] <= 7
    code, out = run("reconstruct", paths["tilted"], "-o", tmp_path / "f.zarr", "--facet-iter", "0")
    assert code == 1 and "--facet-iter: 0 is out of range (must be >= 1)" in out
    assert not (tmp_path / "f.zarr").exists()
    code, out = run("info", volume, "--quick")
    assert code == 0 and "noise model: poisson" in out and "orientation pass:" in out
    assert f"of {record['first_voxels']} voxels (the band" in " ".join(out.split())
    code, out = run("reconstruct", paths["tilted"], "-o", tmp_path / "p.zarr", "--solver", "nnls", "--orientation",
                    "on", "--operator", "procedural")
    assert code == 1 and "--orientation on" in out and "sparse operator" in out
    assert not (tmp_path / "p.zarr").exists()
    code, out = run("reconstruct", paths["tilted"], "-o", tmp_path / "q.zarr", "--orientation", "sometimes")
    assert code == 1 and "--orientation: 'sometimes' is not one of 'auto', 'on', 'off'" in out
    # a P of facets above --max-memory is not built (its non-zeros are counted first): the first
    # solve is kept, and the record says why. The same first solve as above gives the same band,
    # so the facet P of that run needs exactly facet_nnz x FACET_BYTES_PER_NNZ bytes
    from dataclasses import replace

    from nlospipe.progress import QuietProgress
    from nlospipe.reconstruction.problem import FACET_BYTES_PER_NNZ, ReconstructSettings, load_problem, solve_problem
    from nlospipe.solvers.nnls import NNLSSettings

    class NoteCollector(QuietProgress):
        def __init__(self, notes):
            self.notes = notes

        def note(self, message):
            self.notes.append(message)

    settings = ReconstructSettings(solver="nnls", orientation="on", noise_model="poisson", dome=False)
    nnls = NNLSSettings(max_iter=10, facet_max_iter=2)
    need_gb = model_info["operator"]["facet_nnz"] * FACET_BYTES_PER_NNZ / 1e9
    for limit_gb, skipped in ((need_gb * (1 + 1e-6), False), (need_gb * (1 - 1e-6), True)):
        problem = load_problem(paths["tilted"], None, settings)
        notes = []
        problem, _, _ = solve_problem(problem, replace(settings, max_memory_gb=limit_gb), nnls=nnls,
                                      progress=NoteCollector(notes))
        assert ("skipped" in problem.info["orientation"]) is skipped
        assert any("orientation pass skipped" in note and "--max-memory" in note for note in notes) is skipped
    # the tilted board reads tilted in the first solve: no dome is tried there
    problem, _, _ = solve_problem(load_problem(paths["tilted"], None, settings), replace(settings, dome=True),
                                  nnls=nnls)
    assert problem.info["orientation"]["dome"] == {"tried": False, "kept": False, "why": "no part reads flat"}
    # the letters read flat, so a dome is tried; its P must fit beside the plane fit's: with room
    # for the plane's alone, the plane is kept, with a note, and the record says the dome was not tried
    plane, _, _ = solve_problem(load_problem(paths["transient"], None, settings), settings, nnls=nnls)
    need_gb = plane.info["operator"]["facet_nnz"] * FACET_BYTES_PER_NNZ / 1e9
    notes = []
    problem, _, _ = solve_problem(load_problem(paths["transient"], None, settings),
                                  replace(settings, max_memory_gb=need_gb * (1 + 1e-6), dome=True), nnls=nnls,
                                  progress=NoteCollector(notes))
    record = problem.info["orientation"]
    assert record["slopes"] == "plane" and record["dome"] == {"tried": False, "kept": False, "why": "memory budget"}
    assert any("dome" in note and "memory budget" in note for note in notes)
    problem, _, _ = solve_problem(load_problem(paths["transient"], None, settings), replace(settings, dome=True),
                                  nnls=nnls)
    assert problem.info["orientation"]["dome"]["tried"]


def test_info_says_when_the_orientation_pass_was_skipped(stores, tmp_path):
    """A volume whose pass was skipped (its record holds the reason only) is shown as skipped, not as
    a pass of unknown columns."""
    from nlospipe.stores.store import create_store

    _, paths = stores
    source = open_store(paths["tilted"])
    volume = tmp_path / "skipped.zarr"
    metadata = {"model": {"noise_model": "poisson",
                          "orientation": {"skipped": "needs 3.20 GB", "first_solve": {"iterations": 60}}}}
    with create_store(volume, "volume", rig=source.rig, settings={}, inputs=[source], metadata=metadata) as out:
        out.put("volume", np.zeros((2, 2, 2), np.float32))
        for name in ("objective", "primal_residual", "dual_residual", "seconds"):
            out.put(name, np.zeros(1))
    code, out = run("info", volume, "--quick")
    assert code == 0, out
    assert "orientation pass skipped (needs 3.20 GB)" in " ".join(out.split()) and "None columns" not in out


def test_a_rig_in_millimetres_is_caught_at_capture_and_refused_at_reconstruct(tmp_path):
    """Camera and laser positions typed in millimetres: simulate capture warns that no light from
    the box reaches the time bins, and reconstruct refuses, naming both time ranges (it ran 0
    iterations and wrote an empty volume)."""
    text = Path(SMALL).read_text().replace('"../correlation/', f'"{Path(SMALL).parent.parent / "correlation"}/')
    for old, new in (("position = [1.0, 0.0, 2.0]", "position = [1000.0, 0.0, 2000.0]"),
                     ("origin = [1.1, 0.0, 2.0]", "origin = [1100.0, 0.0, 2000.0]")):
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    rig = tmp_path / "mm.toml"
    rig.write_text(text)
    code, out = run("simulate", "capture", "--rig", rig, "--frames", "2", "-o", tmp_path / "c.zarr")
    assert code == 0 and "outside its time bins (22.44-87.78 ns)" in out and "millimetres" in out, out
    assert run("simulate", "correlation", "--rig", rig, "-o", tmp_path / "C.zarr")[0] == 0
    code, out = run("reconstruct", tmp_path / "c.zarr", "--calibration", tmp_path / "C.zarr", "-o", tmp_path / "v.zarr")
    assert code == 1 and "no path through the hidden-volume box lands in the data's time window" in out, out
    assert "the data cover 22.44-87.78 ns" in out and not (tmp_path / "v.zarr").exists()


def test_the_pass_runs_on_facets_facing_the_wall_where_no_column_is_tilted(tmp_path):
    """A flat board facing the wall gives no column a slope; the pass still solves on its band (on
    facets facing the wall), which is more than the first solve (docs/reconstruct.md item 9)."""
    from nlospipe.reconstruction.problem import ReconstructSettings, load_problem, solve_problem

    path = tmp_path / "albedo.zarr"
    assert run("simulate", "transient", "--rig", SMALL, "--scene", "albedo", "-o", path)[0] == 0
    settings = ReconstructSettings(solver="nnls", orientation="on", noise_model="poisson")
    problem, result, _ = solve_problem(load_problem(path, None, settings), settings)
    record = problem.info["orientation"]
    assert "skipped" not in record and record["sloped_columns"] == 0
    assert record["mean_abs_slope_x"] == record["mean_abs_slope_y"] == 0.0
    assert 0 < record["band_voxels"] < record["first_voxels"] and problem.info["operator"]["facet_nnz"] > 0
