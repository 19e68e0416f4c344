"""``nlospipe reconstruct``: a capture (with its calibration) or a transient -> a volume store."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from nlospipe.cli.common import NO_VERIFY_HELP, OUTPUT_HELP, OVERWRITE_HELP, user_errors, with_flag_names


@user_errors
def reconstruct(
    input: Path = typer.Argument(..., help="transient store (pre-factored) or capture store (then --calibration)"),
    output: Path = typer.Option(..., "-o", "--output", help=OUTPUT_HELP),
    calibration: Path = typer.Option(None, "--calibration", help="calibration store (needed for a capture store)"),
    voxel_size: float = typer.Option(None, "--voxel-size", help="voxel edge in metres (default: the rig's)"),
    pixel_bin: int = typer.Option(0, "--pixel-bin", help="bin N x N pixels into one wall patch (0: auto, <= 1 voxel)"),
    kernel: str = typer.Option("linear", "--kernel", help="time kernel of P: linear (2 bins) or gaussian (pulse)"),
    operator: str = typer.Option("sparse", "--operator", help="sparse (cached CSR matrix) or procedural (matrix-free)"),
    max_memory: float = typer.Option(8.0, "--max-memory", help="refuse a sparse P above this many GB"),
    cache_dir: Optional[Path] = typer.Option(
        None, "--cache-dir", help="folder of the operator cache (default: $NLOSPIPE_CACHE, else operators/ beside "
                                  "the input, else ~/.cache/nlospipe/operators when the input's folder is read-only; "
                                  "see 'nlospipe cache')"),
    crop_time: bool = typer.Option(False, "--crop-time/--full-window", metavar="",
                                   help="drop time bins no path reaches (exact; measured: no faster, see "
                                        "docs/benchmarks.md)"),
    prune: float = typer.Option(1e-3, "--prune", help="drop voxels whose strongest geometry weight g is below this "
                                                      "fraction of the strongest in their depth layer (0: keep all)"),
    coarse_to_fine: int = typer.Option(0, "--coarse-to-fine", help="N > 1: first solve with voxels N times the edge, "
                                       "then model only the fine voxels within 1.5 coarse voxels in depth of the "
                                       "coarse surface in the columns it detects; 1: off (whole grid); 0: auto, 2 "
                                       "for voxel edges up to 2.5 cm, else off (measured, docs/benchmarks.md). "
                                       "A surface the coarse solve misses is lost (docs/reconstruct.md)"),
    time_model: str = typer.Option("auto", "--time-model", help="transient input: how the recovered transient's time "
                                   "resolution is modelled after P: weighted (the i-step's time response A, fitted "
                                   "in the metric of the transient's noise; linear i-steps), response (A, unweighted), "
                                   "blur (Gaussian, --time-blur), none, or auto (weighted, else response, else blur "
                                   "for recovered and none for exact transients)"),
    time_blur: float = typer.Option(None, "--time-blur", help="transient input: FWHM (ns) of the Gaussian time blur "
                                    "after P; implies --time-model blur under auto (default width: the laser pulse)"),
    whiten: float = typer.Option(3e-2, "--whiten",
                                 help="relative regularisation of the whitened C (capture input; 0: off)"),
    tv_weight: float = typer.Option(None, "--tv", help="lambda of the TV prior, relative to ||A^T b||_inf "
                                    "(ADMM only; default 0.01)"),
    l1_weight: float = typer.Option(None, "--l1", help="theta of the weighted L1 prior, relative to ||A^T b||_inf "
                                    "(ADMM default 0.05; NNLS default 0, where it must be in [0, 1]: the weight on "
                                    "the column-normalised volume at which the empty volume is optimal is 1)"),
    heightfield: bool = typer.Option(True, "--heightfield/--no-heightfield", metavar="",
                                     help="the omega height-field prior"),
    nonnegative: bool = typer.Option(True, "--nonnegative/--signed", metavar="", help="constrain v >= 0"),
    rounds: int = typer.Option(3, "--irl1-rounds", help="IRL1 re-weighting rounds (paper: 3)"),
    max_iter: int = typer.Option(None, "--max-iter", help="iterations at most: ADMM per IRL1 round (default 30), "
                                 "NNLS per solve (default 60; --facet-iter for the orientation pass)"),
    precondition: bool = typer.Option(False, "--precondition/--no-precondition", metavar="", help="solve for the "
                                      "column-normalised volume w = ||P e_j|| v / max ||P e_j|| (Jacobi "
                                      "preconditioning; see docs/reconstruct.md)"),
    variant: str = typer.Option("exact", "--variant",
                                help="exact (standard ADMM v-step, default) or linearized (paper Alg. 1)"),
    solver_name: str = typer.Option("auto", "--solver", help="admm (the paper's ADMM + IRL1 and priors), nnls "
                                    "(non-negative least squares, FISTA) or auto: nnls where depth is sampled finer "
                                    "than the voxel edge (time-resolved transients), admm otherwise"),
    depth_substeps: int = typer.Option(0, "--depth-substeps", help="split each voxel's depth into N steps (columns "
                                       "unchanged); 0: auto, one step per time-resolution step of path "
                                       "(max(bin, pulse) x c; 1 on PMD rigs)"),
    data_support: str = typer.Option("auto", "--data-support", help="transient input: model only the voxels whose "
                                     "arrival times hold signal in the data for 90 % of the patches that see them: "
                                     "on, off, or auto (on with depth substeps above 1)"),
    noise_model: str = typer.Option("auto", "--noise-model", help="transient input: weigh each time bin by its "
                                    "noise: poisson (variance proportional to the signal, as for photon or path "
                                    "counts; the data's own smoothed signal sets it, whatever its units), uniform, "
                                    "or auto (poisson for time-resolved transients: time model none and depth "
                                    "substeps above 1; uniform otherwise; docs/reconstruct.md)"),
    orientation: str = typer.Option("auto", "--orientation", help="solve once more with every voxel a facet tilted "
                                    "like the surface the first solve found (slopes from its depth map): on, off, or "
                                    "auto (on where NNLS fits a time-resolved transient with the sparse linear "
                                    "operator). The second solve models only the voxels from 8 cm in front of the "
                                    "first surface to 25 cm behind it (docs/reconstruct.md)"),
    dome: bool = typer.Option(True, "--dome/--no-dome", metavar="",
                              help="in the orientation pass (with NNLS), also solve on the slopes of a convex dome "
                                   "over each object (flat at its middle, steep at its outline) and keep that volume "
                                   "where it fits the data better than the plane fit's; stopped early where it is "
                                   "clearly worse (docs/reconstruct.md, \"The dome\")"),
    facet_iter: int = typer.Option(None, "--facet-iter", help="NNLS iterations at most in the orientation pass's "
                                   "solve on facets (default 200; --max-iter sets the first solve's; ADMM uses "
                                   "--max-iter in both)"),
    no_verify: bool = typer.Option(False, "--no-verify", metavar="", help=NO_VERIFY_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help=OVERWRITE_HELP),
):
    """Reconstruct the hidden volume (albedo x coverage per voxel): ADMM + IRL1 (paper Alg. 1) on captures
    and cubic voxels, NNLS then a solve on tilted facets on time-resolved transients (--solver auto)."""
    from dataclasses import replace

    from nlospipe.cli.display import RichProgress, console
    from nlospipe.errors import SettingsError
    from nlospipe.reconstruction.problem import ReconstructSettings
    from nlospipe.solvers.admm import ADMMSettings
    from nlospipe.solvers.nnls import NNLSSettings
    from nlospipe.stages.reconstruct import reconstruct as run

    try:
        settings = ReconstructSettings(voxel_size_m=voxel_size, pixel_bin=pixel_bin, kernel=kernel, operator=operator,
                                       max_memory_gb=max_memory, whiten=whiten, crop_time=crop_time, prune=prune,
                                       time_blur_fwhm_ns=time_blur, time_model=time_model,
                                       coarse_factor=coarse_to_fine, depth_substeps=depth_substeps,
                                       solver=solver_name, data_support=data_support, noise_model=noise_model,
                                       orientation=orientation, dome=dome,
                                       cache_dir=str(cache_dir) if cache_dir is not None else None)
    except ValueError as exc:
        raise SettingsError(with_flag_names(str(exc), {
            "voxel_size_m": "--voxel-size", "pixel_bin": "--pixel-bin", "kernel": "--kernel", "operator": "--operator",
            "max_memory_gb": "--max-memory", "whiten": "--whiten", "time_blur_fwhm_ns": "--time-blur",
            "prune": "--prune", "time_model": "--time-model", "coarse_factor": "--coarse-to-fine",
            "depth_substeps": "--depth-substeps", "solver": "--solver", "data_support": "--data-support",
            "noise_model": "--noise-model", "orientation": "--orientation", "cache_dir": "--cache-dir"},
            leading_only=True)) from exc
    solver = ADMMSettings()
    changes = {k: v for k, v in (("tv_weight", tv_weight), ("l1_weight", l1_weight), ("max_iter", max_iter))
               if v is not None}
    nnls_changes = {k: v for k, v in (("l1_weight", l1_weight), ("max_iter", max_iter), ("facet_max_iter", facet_iter))
                    if v is not None}
    if solver_name != "nnls" and l1_weight is not None and l1_weight > 1:
        nnls_changes.pop("l1_weight")  # an ADMM weight; --solver auto would give NNLS its default
        if solver_name == "auto":
            console.print(f"[yellow]note[/]: --l1 {l1_weight:g} is above NNLS's range [0, 1], so it applies only "
                          f"where --solver auto picks ADMM (captures, cubic voxels); where it picks NNLS "
                          f"(time-resolved transients) NNLS keeps its default. Pass --solver to choose")
    try:
        solver = replace(solver, heightfield=heightfield, nonnegative=nonnegative, irl1_rounds=rounds,
                         variant=variant, precondition=precondition, **changes)
        nnls = NNLSSettings(**nnls_changes)
    except ValueError as exc:
        raise SettingsError(with_flag_names(str(exc), {"max_iter": "--max-iter", "facet_max_iter": "--facet-iter",
                                                       "l1_weight": "--l1", "tv_weight": "--tv",
                                                       "irl1_rounds": "--irl1-rounds",
                                                       "variant": "--variant"})) from exc
    path = run(input, output, calibration, settings, solver, overwrite, RichProgress(), nnls)
    console.print(f"wrote volume store {path}")
