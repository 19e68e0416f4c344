"""``reconstruct``: a transient store, or a capture plus its calibration, -> a ``volume`` store.

The problem is set up and solved by :mod:`nlospipe.reconstruction.problem` (:func:`load_problem`,
:func:`coarse_to_fine`, :func:`solve_problem`); this stage writes the volume store with the
convergence record (objective, residuals and seconds of every iteration) and the model's record.
"""

from __future__ import annotations

import resource
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from nlospipe.progress import QUIET
from nlospipe.reconstruction.problem import (
    POOR_FIT_RESIDUAL,
    ReconstructSettings,
    coarse_to_fine,
    load_problem,
    relative_residual,
    solve_problem,
)
from nlospipe.solvers.admm import ADMMSettings
from nlospipe.solvers.nnls import NNLSSettings
from nlospipe.stores.store import check_output_path, create_store


def reconstruct(input_path: str | Path, output: str | Path, calibration_path: str | Path | None = None,
                settings: ReconstructSettings = ReconstructSettings(), solver: ADMMSettings = ADMMSettings(),
                overwrite: bool = False, progress=QUIET, nnls: NNLSSettings = NNLSSettings()) -> Path:
    """Reconstruct a volume store from a transient store, or a capture plus a calibration store
    (after the coarse stage of :func:`coarse_to_fine` when ``settings.coarse_factor`` asks for one),
    with the solver :func:`choose_solver` picks (``solver`` settings for ADMM, ``nnls`` for NNLS)."""
    output = check_output_path(output, overwrite, [p for p in (input_path, calibration_path) if p is not None],
                               "volume")
    coarse = coarse_to_fine(input_path, calibration_path, settings, solver, progress)
    t0 = time.perf_counter()
    # coarse-to-fine refines cubic voxels (its fine grid is the cubic one)
    problem = load_problem(input_path, calibration_path,
                           settings if coarse is None else replace(settings, depth_substeps=1), progress,
                           active=None if coarse is None else coarse.refinement.active)
    t_model = time.perf_counter() - t0
    problem, result, method = solve_problem(problem, settings, solver, nnls, coarse, progress)
    convergence = {"solver": method, "iterations": len(result.history),
                   "converged": bool(all(result.converged_rounds)),
                   "relative_residual": relative_residual(problem, result.volume)}
    volume = result.volume if coarse is None else coarse.refinement.combine(result.volume)
    t_solve = time.perf_counter() - t0 - t_model
    history = result.history
    metadata = {
        "grid": problem.grid.to_dict(),
        "model": problem.info,
        "converged_rounds": result.converged_rounds,
        "iterations": len(history),
        "seconds_model": t_model,
        "seconds_solve": t_solve,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "operator_norm": result.operator_norm,
        "data_scale": result.data_scale,
        "convergence": convergence,
        # the units of v: calibrated (albedo x coverage) unless the input's data are in arbitrary units
        "calibrated_units": bool(problem.inputs[0].metadata.get("calibrated_units", True)),
    }
    if coarse is not None:
        metadata["coarse_to_fine"] = coarse.record
    if method == "admm" and not all(result.converged_rounds):
        progress.note("note: ADMM reached --max-iter before its residual tolerances in round(s) "
                      f"{[i + 1 for i, c in enumerate(result.converged_rounds) if not c]}")
    progress.note(f"{method}: {convergence['iterations']} iterations, relative data residual "
                  f"{convergence['relative_residual']:.3f}")
    if convergence["relative_residual"] > POOR_FIT_RESIDUAL:
        progress.note(f"warning: the volume explains only {100 * (1 - convergence['relative_residual'] ** 2):.1f} % of "
                      f"the data's energy (relative residual {convergence['relative_residual']:.3f}), so what it "
                      f"detects may be noise: either the data are mostly noise (a PMD capture of few frames: "
                      f"more frames or more light help), or the box and the time axis do not fit them")
    with create_store(output, "volume", rig=problem.rig.to_dict(),
                      settings={"model": asdict(settings), "solver": asdict(solver), "nnls": asdict(nnls)},
                      inputs=problem.inputs, metadata=metadata, overwrite=overwrite) as out:
        out.put("volume", volume)
        out.put("objective", np.array([h.objective for h in history]))
        out.put("primal_residual", np.array([h.primal_residual for h in history]))
        out.put("dual_residual", np.array([h.dual_residual for h in history]))
        out.put("seconds", np.array([h.seconds for h in history]))
    return output
