"""Reconstruction on independent renders (../shared/validation, Mitsuba 3 + mitransient).

The default pipeline (import tal, reconstruct with every default, the default detection) must
find the objects of two validation scenes with few phantom columns, beat filtered backprojection
of the same data, and give the same depth map whatever the data's units. The floors are this
session's measurements less a margin (docs/benchmarks.md, `nlospipe bench validation`); the whole
set is benchmarked, not tested, to keep CI short.
"""

import numpy as np
import pytest

from nlospipe.reconstruction.backprojection import filtered_backprojection
from nlospipe.reconstruction.metrics import compare
from nlospipe.reconstruction.orientation import DOME_MARGIN
from nlospipe.reconstruction.problem import ReconstructSettings, load_problem
from nlospipe.reconstruction.surface import surface_maps, volume_detection
from nlospipe.scenes.stored_truth import truth_for
from nlospipe.solvers.nnls import solve_nnls
from nlospipe.stages.interchange import import_tal
from nlospipe.stages.reconstruct import reconstruct
from nlospipe.stages.validation import DEFAULT_DIR, VOLUME, VOXEL_M
from nlospipe.stores.store import create_store, open_store

pytestmark = pytest.mark.skipif(not (DEFAULT_DIR / "letters.hdf5").exists(),
                                reason=f"validation set not found at {DEFAULT_DIR} (it lives in ../shared)")

# scene: (recall at 10 cm at least, false-positive rate at most); measured 0.94 / 0.088, 0.91 / 0.046
# and (with the dome's slopes, which the sphere's data choose; 0.75 / 0.012 without) 0.90 / 0.036
FLOORS = {"letters": (0.90, 0.11), "boards": (0.86, 0.07), "sphere": (0.86, 0.06)}
SLOPES = {"letters": "plane", "boards": "plane", "sphere": "dome"}


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    folder = tmp_path_factory.mktemp("validation")
    paths = {}
    for scene in FLOORS:
        paths[scene] = folder / f"{scene}.zarr"
        import_tal(DEFAULT_DIR / f"{scene}.hdf5", paths[scene], VOLUME, VOXEL_M, DEFAULT_DIR / f"{scene}.truth.npz")
    return paths


@pytest.mark.parametrize("scene", sorted(FLOORS))
def test_default_reconstruction_finds_the_objects(imported, tmp_path, scene):
    volume = reconstruct(imported[scene], tmp_path / "v.zarr")
    store = open_store(volume, "volume")
    assert store.metadata["convergence"]["solver"] == "nnls"
    assert store.metadata["model"]["depth_substeps"] == 5
    passed = store.metadata["model"]["orientation"]
    assert passed["slopes"] == SLOPES[scene] and passed["dome"]["tried"]
    # the dome is kept only where it explains the data clearly better than the plane fit
    assert passed["dome"]["kept"] == (passed["dome"].get("residual", np.inf)
                                      < DOME_MARGIN * passed["dome"]["plane_residual"])
    if SLOPES[scene] == "plane":  # clearly behind at a checkpoint: stopped early (measured: at iteration 20)
        assert passed["dome"]["stopped_at"] is not None
    from nlospipe.stages.evaluate import evaluate

    metrics = evaluate(volume, imported[scene])
    recall, false_rate = FLOORS[scene]
    assert metrics["recall_10cm"] >= recall
    assert metrics["false_positive_rate"] <= false_rate
    assert abs(metrics["depth_signed_median_m"]) <= 0.025


@pytest.mark.parametrize("scene", sorted(FLOORS))
def test_beats_filtered_backprojection_on_the_same_data(imported, scene):
    """FBP on the classic model (cubic voxels, no data support), as `bench validation` runs it."""
    store = open_store(imported[scene])
    scores = {}
    for name, settings in (("ours", ReconstructSettings()),
                           ("fbp", ReconstructSettings(depth_substeps=1, data_support="off"))):
        problem = load_problem(imported[scene], None, settings)
        if name == "ours":
            volume = solve_nnls(problem.data_op, problem.data, problem.column_norms).volume
        else:
            volume = filtered_backprojection(problem.data_op, problem.data)
        truth = truth_for(store, problem.grid)
        m = compare(volume, problem.grid, truth["depth_m"], truth["albedo"], truth["coverage"])
        scores[name] = m["recall_10cm"] - m["false_positive_rate"]
    assert scores["ours"] > scores["fbp"] + 0.2


def _scaled_copy(source, target, factor):
    """The store at ``source`` with its transient multiplied by ``factor`` (everything else as is)."""
    store = open_store(source)
    with create_store(target, "transient", rig=store.rig, settings=store.settings, metadata=store.metadata) as out:
        for name in store.array_names():
            values = store.array(name)
            out.put(name, values * np.float32(factor) if name == "transient" else values)
    return target


def test_the_depth_map_does_not_depend_on_the_data_units(imported, tmp_path):
    """The whole default pipeline (signal level, data support, noise weights, NNLS, the orientation
    pass and its band, detection) on scaled data."""

    def maps(path, name):
        store = open_store(reconstruct(path, tmp_path / f"v-{name}.zarr"), "volume")
        model = store.metadata["model"]
        grid = load_problem(path, None, ReconstructSettings()).grid
        threshold, relative = volume_detection(store)
        return (surface_maps(store.array("volume"), grid, threshold, relative),
                (model["data_support_voxels"], model["orientation"]["band_voxels"]))

    base, base_voxels = maps(imported["letters"], "base")
    for factor in (1e-3, 1e3):
        scaled, voxels = maps(_scaled_copy(imported["letters"], tmp_path / f"x{factor:g}.zarr", factor), f"{factor:g}")
        assert voxels == base_voxels
        assert np.array_equal(scaled.detected, base.detected)
        same = scaled.detected
        np.testing.assert_allclose(scaled.peak_depth_m[same], base.peak_depth_m[same], atol=1e-4)


def test_the_data_support_keeps_the_true_surfaces(imported):
    """Every occupied column keeps a voxel within 2 cm of its true depth in the carved model."""
    full = load_problem(imported["boards"], None, ReconstructSettings())
    truth = truth_for(open_store(imported["boards"]), full.grid)
    support = np.asarray(full.column_norms > 0)
    z = full.grid.axes[2]
    occupied = np.argwhere(np.isfinite(truth["depth_m"]))
    near = [support[np.abs(z - truth["depth_m"][iy, ix]) <= 0.02, iy, ix].any() for iy, ix in occupied]
    assert np.mean(near) == 1.0
    assert full.info["data_support_voxels"] < 0.1 * full.grid.size


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    path = tmp_path_factory.mktemp("tilted") / "tilted.zarr"
    import_tal(DEFAULT_DIR / "tilted.hdf5", path, VOLUME, VOXEL_M, DEFAULT_DIR / "tilted.truth.npz")
    return path


def test_noise_weights_hold_back_phantoms_on_the_tilted_board(tilted):
    """The default noise model (poisson weights) against uniform weights on the same data (point
    voxels, one solve): the data term is the uniform one times the weights, and the phantom columns
    on the tilted board fall (measured 0.29 -> 0.135 at recall 0.60 -> 0.65, docs/reconstruct.md)."""
    from nlospipe.reconstruction.noise_weights import poisson_weights

    path = tilted
    truth = None
    scores = {}
    for noise in ("uniform", "auto"):
        problem = load_problem(path, None, ReconstructSettings(noise_model=noise))
        scores[noise] = problem
    assert scores["auto"].info["noise_model"] == "poisson" and scores["uniform"].info["noise_model"] == "uniform"
    np.testing.assert_allclose(scores["auto"].data, scores["uniform"].data * poisson_weights(scores["uniform"].data),
                               rtol=1e-5, atol=1e-7 * float(np.abs(scores["auto"].data).max()))
    rates = {}
    for noise, problem in scores.items():
        volume = solve_nnls(problem.data_op, problem.data, problem.column_norms).volume
        truth = truth if truth is not None else truth_for(open_store(path), problem.grid)
        m = compare(volume, problem.grid, truth["depth_m"], truth["albedo"], truth["coverage"])
        rates[noise] = (m["recall_10cm"], m["false_positive_rate"])
    assert rates["auto"][1] <= 0.18 and rates["auto"][1] < rates["uniform"][1] - 0.08
    assert rates["auto"][0] >= rates["uniform"][0] - 0.02


def test_the_orientation_pass_finds_more_of_the_tilted_board(tilted, tmp_path):
    """The default reconstruction (with the orientation pass) against --orientation off on the tilted
    board: measured 0.92 / 0.024 with a signed median depth error of -2.3 cm (the issue's targets:
    0.90, 0.05, 2.5 cm), against 0.65 / 0.135 and -5.2 cm (docs/reconstruct.md items 5-8)."""
    from nlospipe.stages.evaluate import evaluate

    scores = {}
    for mode in ("auto", "off"):
        volume = reconstruct(tilted, tmp_path / f"v-{mode}.zarr", settings=ReconstructSettings(orientation=mode))
        scores[mode] = evaluate(volume, tilted)
        record = open_store(volume, "volume").metadata["model"].get("orientation")
        assert (record is not None) == (mode == "auto")
    on, off = scores["auto"], scores["off"]
    assert on["recall_10cm"] >= 0.90 and on["false_positive_rate"] <= 0.05
    assert abs(on["depth_signed_median_m"]) <= 0.025
    assert (on["recall_10cm"] - on["false_positive_rate"]) > (off["recall_10cm"] - off["false_positive_rate"]) + 0.1
    assert abs(on["depth_signed_median_m"]) < abs(off["depth_signed_median_m"]) - 0.01
