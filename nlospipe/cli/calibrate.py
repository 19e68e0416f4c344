"""``nlospipe calibrate``: the PMD correlation matrix C (and optionally the wall geometry)."""

from __future__ import annotations

from pathlib import Path

import typer

from nlospipe.cli.common import (
    NO_VERIFY_HELP,
    OUTPUT_HELP,
    OVERWRITE_HELP,
    RIG_HELP,
    load_rig_option,
    user_errors,
    with_flag_names,
)


@user_errors
def calibrate(
    capture: Path = typer.Argument(..., help="calibration_capture store (the delay sweep of a directly lit patch)"),
    rig: Path = typer.Option(..., "--rig", help=RIG_HELP),
    output: Path = typer.Option(..., "-o", "--output", help=OUTPUT_HELP),
    model: str = typer.Option("measured", "--model",
                              help="C from the sweep itself (measured) or its harmonic fit "
                                   "(fundamental + 3 harmonics)"),
    geometry: Path = typer.Option(None, "--geometry",
                                  help="geometry file (TOML): target images and/or measured wall points and "
                                       "laser spot"),
    saturation_limit: float = typer.Option(0.8, "--saturation-limit",
                                           help="reject rows with a tap above this fraction of ADC full scale"),
    time_offset: float = typer.Option(0.0, "--time-offset",
                                      help="known electronic delay offset added to every delay, ns"),
    ambient_dn: float = typer.Option(None, "--ambient-dn",
                                     help="laser-off A + B level in DN (default: the capture's laser-off reading)"),
    no_verify: bool = typer.Option(False, "--no-verify", metavar="", help=NO_VERIFY_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help=OVERWRITE_HELP),
):
    """Estimate C (DN per electron, measurements x time bins) from a delay sweep; write a calibration store."""
    from nlospipe.cli.display import RichProgress, console
    from nlospipe.errors import SettingsError
    from nlospipe.stages.calibrate import CalibrateSettings
    from nlospipe.stages.calibrate import calibrate as run

    try:
        settings = CalibrateSettings(model, saturation_limit, time_offset, ambient_dn)
    except ValueError as exc:
        raise SettingsError(with_flag_names(str(exc), {"model": "--model", "saturation_limit": "--saturation-limit",
                                                       "time_offset_ns": "--time-offset", "ambient_dn": "--ambient-dn"})
                            ) from exc
    summary = run(capture, output, load_rig_option(rig), settings, geometry, overwrite, RichProgress())
    console.print(f"wrote calibration store {summary['output']} (condition number {summary['condition_number']:.4g}, "
                  f"{summary['rejected_rows']} rejected rows, {summary['seconds']:.2f} s)")
