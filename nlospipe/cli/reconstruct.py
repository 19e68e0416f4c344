"""``nlospipe reconstruct``, ``render`` and ``evaluate``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from nlospipe.cli.common import OUTPUT_HELP, OVERWRITE_HELP, user_errors

THRESHOLD_HELP = ("detection threshold on a column's peak value (albedo x covered fraction; a white board "
                  "filling a voxel face reads about 0.8)")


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
    crop_time: bool = typer.Option(False, "--crop-time/--full-window", help="drop time bins no path reaches (exact; measured: no faster, see docs/benchmarks.md)"),
    prune: float = typer.Option(1e-3, "--prune", help="drop voxels whose strongest g is below this fraction of the maximum"),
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
    whiten: float = typer.Option(3e-2, "--whiten", help="relative regularisation of the whitened C (capture input; 0: off)"),
    tv_weight: float = typer.Option(None, "--tv", help="lambda of the TV prior, relative to ||A^T b||_inf"),
    l1_weight: float = typer.Option(None, "--l1", help="theta of the weighted L1 prior, relative to ||A^T b||_inf"),
    heightfield: bool = typer.Option(True, "--heightfield/--no-heightfield", help="the omega height-field prior"),
    nonnegative: bool = typer.Option(True, "--nonnegative/--signed", help="constrain v >= 0"),
    rounds: int = typer.Option(3, "--irl1-rounds", help="IRL1 re-weighting rounds (paper: 3)"),
    max_iter: int = typer.Option(None, "--max-iter", help="ADMM iterations per IRL1 round at most"),
    precondition: bool = typer.Option(False, "--precondition/--no-precondition", help="solve for the column-normalised "
                                      "volume w = ||P e_j|| v / max ||P e_j|| (Jacobi preconditioning; see docs/reconstruct.md)"),
    variant: str = typer.Option("exact", "--variant", help="exact (standard ADMM v-step, default) or linearized (paper Alg. 1)"),
    overwrite: bool = typer.Option(False, "--overwrite", help=OVERWRITE_HELP),
):
    """Reconstruct the hidden volume (albedo x coverage per voxel) with ADMM + IRL1 (paper Alg. 1)."""
    from dataclasses import replace

    from nlospipe.cli.display import RichProgress, console
    from nlospipe.errors import SettingsError
    from nlospipe.solvers.admm import ADMMSettings
    from nlospipe.stages.reconstruct import ReconstructSettings, reconstruct as run

    if kernel not in ("linear", "gaussian"):
        raise SettingsError(f"--kernel must be linear or gaussian, got {kernel!r}")
    if operator not in ("sparse", "procedural"):
        raise SettingsError(f"--operator must be sparse or procedural, got {operator!r}")
    if voxel_size is not None and not (0.001 <= voxel_size <= 1.0):
        raise SettingsError("--voxel-size must be between 0.001 and 1 m")
    if pixel_bin < 0:
        raise SettingsError("--pixel-bin must be 0 (auto) or positive")
    solver = ADMMSettings()
    changes = {k: v for k, v in (("tv_weight", tv_weight), ("l1_weight", l1_weight), ("max_iter", max_iter)) if v is not None}
    try:
        solver = replace(solver, heightfield=heightfield, nonnegative=nonnegative, irl1_rounds=rounds,
                         variant=variant, precondition=precondition, **changes)
    except ValueError as exc:
        raise SettingsError(str(exc)) from exc
    if whiten < 0:
        raise SettingsError("--whiten must be >= 0")
    if not 0 <= prune < 1:
        raise SettingsError("--prune must be in [0, 1)")
    if not 0 <= coarse_to_fine <= 8:
        raise SettingsError("--coarse-to-fine must be 0 (auto), 1 (off) or a factor up to 8")
    if time_blur is not None and time_blur < 0:
        raise SettingsError("--time-blur must be >= 0 ns")
    settings = ReconstructSettings(voxel_size_m=voxel_size, pixel_bin=pixel_bin, kernel=kernel, operator=operator,
                                   max_memory_gb=max_memory, whiten=whiten, crop_time=crop_time, prune=prune,
                                   time_blur_fwhm_ns=time_blur, time_model=time_model, coarse_factor=coarse_to_fine)
    path = run(input, output, calibration, settings, solver, overwrite, RichProgress())
    console.print(f"wrote volume store {path}")


@user_errors
def render(
    volume: Path = typer.Argument(..., help="volume store"),
    output: Path = typer.Option(..., "-o", "--output", help="folder for the TIFF, PNG and PLY files"),
    threshold: float = typer.Option(None, "--threshold", help=THRESHOLD_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace existing figures in the folder"),
):
    """Write depth (metres) and albedo maps as 32-bit TIFF and PNG, and the surface as PLY."""
    from nlospipe.cli.display import console
    from nlospipe.stages.render import render as run
    from nlospipe.stages.surface import DEFAULT_THRESHOLD

    files = run(volume, output, DEFAULT_THRESHOLD if threshold is None else threshold, overwrite)
    console.print(f"wrote {len(files)} files to {output}")


@user_errors
def evaluate(
    volume: Path = typer.Argument(..., help="volume store"),
    truth: Path = typer.Option(..., "--truth", help="simulated capture or transient store with ground truth"),
    threshold: float = typer.Option(None, "--threshold", help=THRESHOLD_HELP),
    as_json: bool = typer.Option(False, "--json", help="print the metrics as one JSON object"),
    against: Path = typer.Option(None, "--against", help="another volume store on the same grid (e.g. the joint "
                                 "reconstruction): also report the median depth difference (m) where both detect"),
):
    """Compare a volume with the ground truth: depth error (m), detection, edges, albedo."""
    from rich.table import Table

    from nlospipe.cli.display import console
    from nlospipe.stages.evaluate import evaluate as run
    from nlospipe.stages.surface import DEFAULT_THRESHOLD

    metrics = run(volume, truth, DEFAULT_THRESHOLD if threshold is None else threshold, against)
    if as_json:
        typer.echo(json.dumps({k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in metrics.items()}))
        return
    table = Table(title=f"{volume} against {truth}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in metrics.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
