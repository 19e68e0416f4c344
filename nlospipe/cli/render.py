"""``nlospipe render``: the depth and albedo maps, the surface and the volume as figures."""

from __future__ import annotations

from pathlib import Path

import typer

from nlospipe.cli.common import NO_VERIFY_HELP, RELATIVE_HELP, THRESHOLD_HELP, check_detection, user_errors


@user_errors
def render(
    volume: Path = typer.Argument(..., help="volume store"),
    output: Path = typer.Option(..., "-o", "--output", help="folder for the figures: TIFF, PNG, PLY, and the volume as "
                                                            "OME-Zarr and ImageJ TIFF"),
    threshold: float = typer.Option(None, "--threshold", help=THRESHOLD_HELP),
    relative: float = typer.Option(None, "--relative", help=RELATIVE_HELP),
    no_verify: bool = typer.Option(False, "--no-verify", metavar="", help=NO_VERIFY_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help="replace existing figures in the folder"),
):
    """Write depth (metres) and albedo maps as 32-bit TIFF and PNG, and the surface as PLY."""
    from nlospipe.cli.display import console
    from nlospipe.stages.render import render as run

    check_detection(threshold, relative)
    files, maps = run(volume, output, threshold, overwrite, relative)
    console.print(f"wrote {len(files)} files to {output}: {int(maps.detected.sum())} columns detected "
                  f"(threshold {maps.threshold:.4g})")
    if not maps.detected.any():
        console.print("[yellow]warning[/]: no column is detected, so the depth map is empty; the volume may hold no "
                      "signal, or try a lower --relative (or --threshold)")
