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
   also at the oracle threshold that maximises ``recall_10cm - false_positive_rate``;
4. times ``default`` twice in its child process: cold (the first run, what a command-line
   ``reconstruct`` pays, numba's loading of its compiled kernels included) and warm (a second run
   in the same process);
5. where y-tal is installed in its own environment (:data:`PEER_PYTHON`, or the interpreter passed),
   runs ``scripts/bench_ytal.py`` on the scene in its own processes (y-tal is GPL-3: never
   imported here) and reports the time ratios ``default / bp`` and ``default / fbp``, cold to cold
   and warm to warm (:func:`time_ratios`).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import resource
import subprocess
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
PEER_SCRIPT = ROOT / "scripts" / "bench_ytal.py"
"""The peer benchmark (y-tal's ``bp`` and ``fbp``), run in its own process and environment."""
PEER_PYTHON = ROOT / ".venv-ytal" / "bin" / "python"
"""Where the peer's environment is looked for by default (set-up: ``scripts/bench_ytal.py``)."""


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
    """Child process: one configuration on one imported scene (``warm``: time it a second time)."""
    config, transient, calibration, warm = args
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
    iterations, result = 0, None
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
    row = {"config": config, "solver": method, "seconds_model": t_model, "seconds_solve": t_solve,
           "seconds_total": t_model + t_solve, "seconds_warm_total": None, "iterations": iterations,
           "relative_residual": relative_residual(problem, volume) if method != "fbp" else None,
           "depth_substeps": problem.info["depth_substeps"], "pixel_bin": problem.info["pixel_bin"],
           "operator_nnz": problem.info["operator"].get("facet_nnz", problem.info["operator"].get("nnz")),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, "metrics": metrics}
    if warm:  # the same work again in this process (numba's kernels loaded, the files in the page
        del problem, volume, result  # cache), after the peak memory above was read and the first run let go
        t2 = time.perf_counter()
        solve_problem(load_problem(transient, calibration, settings), settings)
        row["seconds_warm_total"] = time.perf_counter() - t2
    return row


@dataclass
class ValidationResult:
    machine: str
    folder: str
    rows: list[dict] = field(default_factory=list)
    import_s: dict = field(default_factory=dict)
    peers: list[dict] = field(default_factory=list)
    """y-tal's rows (``scripts/bench_ytal.py``: scene, method, seconds, seconds_warm, scores)."""
    peer_note: str | None = None
    """Why the peers did not run (or ran only in part), None when they ran."""
    ratios: list[dict] = field(default_factory=list)
    """:func:`time_ratios` of the run."""


def run_peer(python: str | Path, folder: str | Path, scene: str, out_dir: Path) -> list[dict]:
    """y-tal's ``bp`` and ``fbp`` on one scene: ``scripts/bench_ytal.py`` run by the interpreter
    ``python`` of y-tal's own environment, in its own processes; its rows. An error naming the
    cause when it fails."""
    target = out_dir / f"ytal-{scene}.json"
    command = [str(python), str(PEER_SCRIPT), str(folder), "--scenes", scene, "-o", str(target)]
    try:
        subprocess.run(command, check=True, capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        tail = (getattr(exc, "stderr", None) or str(exc)).strip().splitlines()[-1:]
        raise NlosError(f"the peer benchmark failed on {scene!r} ({' '.join(command)}): {' '.join(tail)}") from exc
    return json.loads(target.read_text())


def time_ratios(result: ValidationResult) -> list[dict]:
    """Per scene with a ``default`` row and peer rows: ``default``'s time over y-tal's ``bp`` and
    ``fbp``, cold to cold (each the first run in a fresh process) and warm to warm (a second run in
    the same process); ours is model + solve (reading the store included), theirs the solve alone."""
    ours = {row["scene"]: row for row in result.rows if row["config"] == "default"}
    ratios = []
    for scene, row in ours.items():
        peers = {p["method"]: p for p in result.peers if p["scene"] == scene}
        if not peers:
            continue
        entry = {"scene": scene, "seconds": row["seconds_total"], "seconds_warm": row.get("seconds_warm_total")}
        for method, peer in sorted(peers.items()):
            entry[f"{method}_seconds"], entry[f"{method}_seconds_warm"] = peer["seconds"], peer.get("seconds_warm")
            entry[f"ratio_{method}"] = row["seconds_total"] / peer["seconds"]
            warm = (entry["seconds_warm"], peer.get("seconds_warm"))
            entry[f"ratio_{method}_warm"] = warm[0] / warm[1] if None not in warm else None
        ratios.append(entry)
    return ratios


def run_validation(out_dir: str | Path, configs=DEFAULT_CONFIGS, scenes=SCENES, folder: str | Path | None = None,
                   progress=QUIET, peer_python: str | Path | None = None) -> ValidationResult:
    """Import every scene (once) and run every configuration on it (module docstring); with
    ``peer_python`` (the interpreter of y-tal's environment) also y-tal on each scene."""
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
                    row = pool.apply(_run_config, ((config, source, calibration, config == "default"),))
                row["scene"] = scene
                result.rows.append(row)
                m = row["metrics"]
                advance(1, status=f"{scene} {config}: {row['seconds_total']:.1f} s, recall {m['recall_10cm']:.2f}, "
                                  f"false positives {m['false_positive_rate']:.2f}")
            if peer_python is not None and result.peer_note is None:
                try:
                    result.peers += run_peer(peer_python, result.folder, scene, out)
                except NlosError as exc:
                    result.peer_note = str(exc)
                    progress.note(f"note: {exc}; the peers are left out from here on")
    result.ratios = time_ratios(result)
    return result
