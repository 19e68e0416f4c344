"""``scripts/given_depths_fit.py``: the exact bounded fit, the layer voxels, and the script on a
small-rig capture."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import lsq_linear
from script_loader import load_script


def _script():
    return load_script("given_depths_fit")


def test_the_bounded_fit_is_the_exact_minimiser():
    script = _script()
    rng = np.random.default_rng(3)
    a = rng.normal(size=(60, 12)) * rng.uniform(0.01, 100, 12)  # badly scaled columns
    a[:, 5] = 0.0  # a column no datum sees
    b = a @ rng.uniform(-0.5, 1.5, 12) + rng.normal(0, 0.1, 60)
    fit = script.bounded_fit(a.T @ a, a.T @ b, 1.0)
    reference = lsq_linear(a, b, bounds=(0.0, 1.0), method="trf", tol=1e-12, max_iter=10000).x
    assert fit[5] == 0.0 and np.all(fit >= 0) and np.all(fit <= 1 + 1e-12)
    assert np.sum((a @ fit - b) ** 2) == pytest.approx(np.sum((a @ reference - b) ** 2), rel=1e-8)
    assert np.delete(fit, 5) == pytest.approx(np.delete(reference, 5), abs=1e-6)


def test_the_binary_descent_finds_the_drawing_that_made_noise_free_data():
    script = _script()
    rng = np.random.default_rng(5)
    a = rng.normal(size=(80, 10))
    layer = np.array([0] * 5 + [1] * 5)
    true_mask = np.array([1, 1, 0, 1, 0, 0, 1, 1, 0, 0], bool)
    b = a @ np.where(true_mask, np.where(layer == 0, 0.8, 0.3), 0.0)
    gram, rhs = a.T @ a, a.T @ b
    start = true_mask.copy()
    start[[0, 2, 9]] = ~start[[0, 2, 9]]  # three voxels off
    mask, v, flips = script.binary_descent(gram, rhs, layer, start, 1.0)
    assert np.array_equal(mask, true_mask) and flips == 3
    assert v[true_mask & (layer == 0)] == pytest.approx(0.8) and v[true_mask & (layer == 1)] == pytest.approx(0.3)
    assert script.binary_descent(gram, rhs, layer, true_mask, 1.0)[2] == 0  # the truth: no flip improves it
    assert script.layer_albedos(gram, rhs, layer, true_mask, 1.0) == pytest.approx([0.8, 0.3])


def test_layer_albedos_keep_to_their_bounds_and_a_dark_layer_empties_and_an_empty_one_fills():
    script = _script()
    rng = np.random.default_rng(6)
    a = rng.normal(size=(50, 6))
    layer = np.array([0, 0, 0, 1, 1, 1])
    b = a @ np.array([2.0, 2.0, 0.0, 0.0, 0.0, 0.0])  # layer 0 wants albedo 2, above the bound
    gram, rhs = a.T @ a, a.T @ b
    mask = np.array([1, 1, 0, 0, 0, 0], bool)
    assert script.layer_albedos(gram, rhs, layer, mask, 1.0) == pytest.approx([1.0, 0.0])  # bounded; empty: 0
    b = a @ np.array([0.0, 0.0, 0.0, 0.5, 0.5, 0.0])  # all of the light in layer 1, which starts empty;
    # layer 0's voxel fits at albedo 0, so it draws nothing and is emptied
    mask, v, _ = script.binary_descent(a.T @ a, a.T @ b, layer, np.array([1, 0, 0, 0, 0, 0], bool), 1.0)
    assert mask.tolist() == [False, False, False, True, True, False] and v[3] == pytest.approx(0.5)


def test_noise_draws_scatter_like_the_noise_they_stand_for():
    """On a well-posed problem with loose bounds the bounded fit is the unconstrained one, whose
    gain over the truth is chi^2 with as many degrees of freedom as voxels: mean 8 over 400 draws."""
    script = _script()
    rng = np.random.default_rng(7)
    a = rng.normal(size=(200, 8)) * np.array([1, 2, 3, 4, 5, 6, 7, 8.0])
    truth = np.full(8, 50.0)
    gram = a.T @ a
    gains = []
    for fit, rhs in script.noise_draws(gram, gram @ truth, 100.0, 400, seed=1):
        gains.append(script.chi2(gram, rhs, 0.0, truth) - script.chi2(gram, rhs, 0.0, fit))
    assert np.mean(gains) == pytest.approx(8.0, rel=0.15) and min(gains) >= 0


def test_layer_voxels_take_whole_layers_where_the_truth_is():
    script = _script()
    truth = np.zeros((4, 3, 5))
    truth[1, 0, 0] = 0.5
    truth[3, 2, 4] = 1.0
    active = np.ones(truth.shape, bool)
    active[1, 1, :] = False  # pruned voxels stay out
    voxels = script.layer_voxels(truth, active)
    z = voxels // 15
    assert sorted(set(z.tolist())) == [1, 3] and voxels.size == 15 + 10
    assert not np.isin(np.ravel_multi_index((1, 1, 2), truth.shape), voxels)


def test_the_script_on_a_simulated_capture(letters_capture, capsys):
    store, calibration, folder = letters_capture
    out = _script().main([str(store), "--calibration", str(calibration), "--map", "--binary", "--noise-draws", "2",
                          "--json", str(folder / "out.json")])
    # the exact minimiser over a set that holds the scaled truth fits at least as well as it (the
    # truth's largest value, 0.9, times its scale stays below --upper 1 here)
    assert out["truth_scale"] * 0.9 <= 1.0
    assert out["fit_chi2_per_datum"] <= out["truth_chi2_per_datum"] + 1e-9
    # the same data term as lateral_information --facets: the same truth chi^2
    facets = load_script("lateral_information").main([str(store), "--calibration", str(calibration), "--facets"])
    assert out["truth_chi2_per_datum"] == pytest.approx(facets["truth_chi2_per_datum"], rel=1e-6)
    assert 0 < out["overlap_mass"] <= min(out["fit_mass"], out["truth_mass"]) + 1e-9
    assert out["truth_scale"] > 0 and out["truth_missing_from_layers"] == pytest.approx(0.0, abs=1e-6)
    assert 0 <= out["recall_10cm"] <= 1 and out["data_distance_chi2"] >= 0
    assert json.loads((folder / "out.json").read_text())["voxels"] == out["voxels"]
    for row in out["binary"].values():  # a descent never ends above where it started
        assert row["voxels"] > 0 and 0 < row["chi2_per_datum"] <= row["start_chi2_per_datum"]
    assert len(out["noise_draws"]) == 2 and all(row["gain_chi2"] >= -1e-6 for row in out["noise_draws"])
    printed = capsys.readouterr().out
    assert "chi^2 per datum: the fit" in printed and "layer " in printed
    with pytest.raises(SystemExit, match="--max-gb"):
        _script().main([str(store), "--calibration", str(calibration), "--max-gb", "1e-9"])
    with pytest.raises(SystemExit, match="--upper must be positive"):
        _script().main([str(store), "--calibration", str(calibration), "--upper", "0"])
