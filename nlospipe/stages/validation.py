"""``nlospipe bench validation``: accuracy and speed on independent renders (``../shared/validation``).

The validation set holds transient captures rendered by Mitsuba 3 + mitransient (a renderer that
shares no code or model with ours) in the paper rig's geometry, as y-tal HDF5 files with a
ground-truth depth and albedo map each (its README). For every scene this bench

1. imports the file (``nlospipe import tal``, 5 cm voxels over the paper rig's box, the truth map
   on the volume's columns), afresh every run;
2. runs each configuration on it, in a child process (own peak memory), timing model and solve:

   ``default``  ``reconstruct`` with every setting at its default (what a user gets);
   ``admm``     the same model solved with the paper's ADMM + IRL1 and priors (``--solver admm``);
   ``wall1``    ``default`` with every wall point its own patch (``--pixel-bin 1``; the automatic bin
                makes patches up to one voxel wide, 2 x 2 points here);
   ``points``   ``default`` without the orientation pass (``--orientation off``: point voxels, one
                solve; the fast path);
   ``fbp``      the baseline: filtered backprojection of the same data
                (:func:`nlospipe.reconstruction.backprojection.filtered_backprojection`) on the classic model: cubic
                5 cm voxels, every voxel the geometry reaches (no depth substeps, no data support);
   ``pmd``      the joint path on this light transport: the render measured by the paper rig's PMD
                sensor (``simulate capture --from-transient``, :data:`PMD_FRAMES` frames), a simulated
                calibration sweep of that rig calibrated into ``C`` (once per scene, kept), then
                ``reconstruct CAPTURE --calibration C`` with every setting at its default (``C P``);

3. scores each volume as a user sees it: with the default detection
   (:func:`nlospipe.reconstruction.metrics.compare`: ``recall_10cm`` over all occupied 5 cm columns,
   ``false_positive_rate`` over the empty ones, the signed median depth error), and, for
   comparison with the peers' numbers in the validation README (scored at their best threshold),
   also at the oracle threshold that maximises ``recall_10cm - false_positive_rate``.
"""

from __future__ import annotations

import multiprocessing as mp
import resource
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from nlospipe.errors import NlosError, SettingsError, default_sigterm
from nlospipe.progress import QUIET

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DIR = ROOT.parent / "shared" / "validation"
"""Where the validation set lies beside a checkout (``../shared/validation``)."""

SCENES = ("boards", "tilted", "sphere", "letters")
VOLUME = (-1.25, -0.75, 1.5, 0.25, 0.75, 3.5)
"""The paper rig's hidden-volume box (metres), the box the validation README scores on."""
VOXEL_M = 0.05
CONFIGS = ("default", "admm", "fbp", "wall1", "points", "pmd")
DEFAULT_CONFIGS = ("default", "points", "admm", "fbp")
PMD_RIG = ROOT / "calib" / "rigs" / "paper.toml"
"""The sensor rig of the ``pmd`` configuration."""
PMD_FRAMES = 10
"""Frames of the ``pmd`` capture (the paper's 4-minute capture); the calibration sweep has 500."""


def validation_files(folder: str | Path | None, scenes=SCENES) -> dict[str, tuple[Path, Path]]:
    """``{scene: (SCENE.hdf5, SCENE.truth.npz)}`` in ``folder`` (default :data:`DEFAULT_DIR`);
    an error naming the folder when a file is missing."""
    folder = Path(folder) if folder is not None else DEFAULT_DIR
    files = {}
    for scene in scenes:
        capture, truth = folder / f"{scene}.hdf5", folder / f"{scene}.truth.npz"
        if not capture.exists() or not truth.exists():
            raise NlosError(f"validation scene {scene!r}: {capture} or {truth} is missing (the validation set lives "
                            f"in ../shared/validation beside the checkout; pass --validation-dir)")
        files[scene] = (capture, truth)
    return files


def oracle_scores(volume: np.ndarray, grid, truth: dict, steps: int = 100) -> dict:
    """``recall_10cm`` and ``false_positive_rate`` (:func:`nlospipe.reconstruction.metrics.compare`) at the
    absolute threshold, of ``steps`` levels between 0 and the largest column peak, that maximises
    their difference: the scoring of the peers in the validation README. ``truth`` as
    :func:`nlospipe.scenes.stored_truth.truth_for` returns it."""
    from nlospipe.reconstruction.metrics import compare

    top = float(np.asarray(volume).max(axis=0).max())
    best = {"oracle_recall_10cm": 0.0, "oracle_false_positive_rate": 0.0, "oracle_threshold": top}
    if top <= 0:
        return best
    score = -np.inf
    for level in np.linspace(0.0, top, steps + 1)[1:]:
        m = compare(volume, grid, truth["depth_m"], truth["albedo"], truth["coverage"], threshold=float(level))
        if m["recall_10cm"] - m["false_positive_rate"] > score:
            score = m["recall_10cm"] - m["false_positive_rate"]
            best = {"oracle_recall_10cm": m["recall_10cm"], "oracle_false_positive_rate": m["false_positive_rate"],
                    "oracle_threshold": float(level)}
    return best


def prepare_pmd(transient: Path, folder: Path) -> tuple[Path, Path]:
    """The ``pmd`` configuration's capture and calibration of one imported scene, written once into
    ``folder`` (``pmd-capture-SCENE.zarr``, ``pmd-calibration-SCENE.zarr``) and reused after."""
    from nlospipe.rig.config import load_rig, rig_from_dict
    from nlospipe.stages.calibrate import calibrate
    from nlospipe.stages.simulate import write_calibration_capture, write_capture_from_transient
    from nlospipe.stores.store import open_store

    name = transient.stem.removeprefix("transient-")
    capture = folder / f"pmd-capture-{name}.zarr"
    calibration = folder / f"pmd-calibration-{name}.zarr"
    if not capture.exists():
        write_capture_from_transient(load_rig(PMD_RIG), transient, PMD_FRAMES, 0, capture)
    if not calibration.exists():
        rig = rig_from_dict(open_store(capture, "capture").rig)
        sweep = folder / f"pmd-sweep-{name}.zarr"
        write_calibration_capture(rig, 500, 0, sweep, overwrite=True)
        calibrate(sweep, calibration, rig)
    return capture, calibration


def _run_config(args) -> dict:
    """Child process: one configuration on one imported scene."""
    config, transient, calibration = args
    from nlospipe.reconstruction.backprojection import filtered_backprojection
    from nlospipe.reconstruction.metrics import compare
    from nlospipe.reconstruction.problem import (
        ReconstructSettings,
        choose_solver,
        load_problem,
        relative_residual,
        solve_problem,
    )
    from nlospipe.reconstruction.surface import default_detection
    from nlospipe.scenes.stored_truth import truth_for
    from nlospipe.stores.store import open_store

    settings = ReconstructSettings()
    if config == "admm":
        settings = replace(settings, solver="admm")
    if config == "fbp":
        settings = replace(settings, depth_substeps=1, data_support="off")
    if config == "wall1":
        settings = replace(settings, pixel_bin=1)
    if config == "points":
        settings = replace(settings, orientation="off")
    t0 = time.perf_counter()
    problem = load_problem(transient, calibration, settings)
    t_model = time.perf_counter() - t0
    t1 = time.perf_counter()
    method = "fbp" if config == "fbp" else choose_solver(settings.solver, problem.info["depth_substeps"])
    iterations = 0
    if method == "fbp":
        volume = filtered_backprojection(problem.data_op, problem.data)
    else:  # as reconstruct solves: the chosen solver, then the orientation pass where it applies
        problem, result, method = solve_problem(problem, settings)
        volume, iterations = result.volume, len(result.history)
    t_solve = time.perf_counter() - t1
    store = open_store(transient)
    truth = truth_for(store, problem.grid)
    detection = default_detection(bool(store.metadata.get("calibrated_units", True)))
    metrics = compare(volume, problem.grid, truth["depth_m"], truth["albedo"], truth["coverage"], *detection)
    metrics |= oracle_scores(volume, problem.grid, truth)
    return {"config": config, "solver": method, "seconds_model": t_model, "seconds_solve": t_solve,
            "seconds_total": t_model + t_solve, "iterations": iterations,
            "relative_residual": relative_residual(problem, volume) if method != "fbp" else None,
            "depth_substeps": problem.info["depth_substeps"], "pixel_bin": problem.info["pixel_bin"],
            "operator_nnz": problem.info["operator"].get("facet_nnz", problem.info["operator"].get("nnz")),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, "metrics": metrics}


@dataclass
class ValidationResult:
    machine: str
    folder: str
    rows: list[dict] = field(default_factory=list)
    import_s: dict = field(default_factory=dict)


def run_validation(out_dir: str | Path, configs=DEFAULT_CONFIGS, scenes=SCENES, folder: str | Path | None = None,
                   progress=QUIET) -> ValidationResult:
    """Import every scene (once) and run every configuration on it (module docstring)."""
    from nlospipe.machine import machine_description
    from nlospipe.stages.interchange import import_tal

    unknown = [c for c in configs if c not in CONFIGS]
    if unknown or not configs:
        raise SettingsError(f"unknown validation configuration(s) {unknown}; choose from {', '.join(CONFIGS)}")
    files = validation_files(folder, scenes)
    out = Path(out_dir) / "validation"
    out.mkdir(parents=True, exist_ok=True)
    result = ValidationResult(machine_description(), str(Path(folder or DEFAULT_DIR).resolve()))
    context = mp.get_context("fork")
    with progress.task("bench validation", total=len(files) * len(configs)) as advance:
        for scene, (capture, truth) in files.items():
            transient = out / f"transient-{scene}.zarr"
            t = time.perf_counter()
            # imported afresh every run (1-2 s a scene): an import kept from an older nlospipe could
            # lack what today's import records (its units, for one)
            import_tal(capture, transient, VOLUME, VOXEL_M, truth, overwrite=True)
            result.import_s[scene] = time.perf_counter() - t
            pmd = prepare_pmd(transient, out) if "pmd" in configs else None
            for config in configs:
                source, calibration = (str(pmd[0]), str(pmd[1])) if config == "pmd" else (str(transient), None)
                with context.Pool(1, initializer=default_sigterm) as pool:
                    row = pool.apply(_run_config, ((config, source, calibration),))
                row["scene"] = scene
                result.rows.append(row)
                m = row["metrics"]
                advance(1, status=f"{scene} {config}: {row['seconds_total']:.1f} s, recall {m['recall_10cm']:.2f}, "
                                  f"false positives {m['false_positive_rate']:.2f}")
    return result
