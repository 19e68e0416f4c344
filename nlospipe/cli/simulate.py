"""``nlospipe simulate``: the built-in simulated rig."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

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

app = typer.Typer(help="Simulate PMD captures of hidden scenes on a rig (no hardware needed).",
                  no_args_is_help=True)

SCENE_HELP = "hidden scene: letters, albedo, albedo_depth, mirror, tilted, heightfield, empty"
FRAMES_HELP = "frames averaged per measurement (10 ms each on the paper rig)"
SEED_HELP = "random seed of the noise and the surface sampling"
AMBIENT_HELP = "ambient room light (irradiance from the rig file's ambient section) on or off"
SAMPLES_HELP = "surface samples per voxel edge (sub-voxel sampling of the continuous scene)"


def _scene_settings(scene, frames, seed, ambient, samples_per_voxel):
    from nlospipe.errors import SettingsError
    from nlospipe.stages.simulate import SceneSettings

    try:
        return SceneSettings(scene, frames, seed, ambient, samples_per_voxel)
    except ValueError as exc:
        raise SettingsError(with_flag_names(str(exc), {"scene": "--scene", "frames": "--frames", "seed": "--seed",
                                                       "samples_per_voxel": "--samples-per-voxel"},
                                            leading_only=True)) from exc


@app.command("capture")
@user_errors
def capture(
    rig: Path = typer.Option(..., "--rig", help=RIG_HELP),
    scene: Optional[str] = typer.Option(None, "--scene", help=SCENE_HELP + " (default: letters)"),
    frames: int = typer.Option(10, "--frames", help=FRAMES_HELP),
    seed: int = typer.Option(0, "--seed", help=SEED_HELP),
    ambient: bool = typer.Option(True, "--ambient/--no-ambient", metavar="", help=AMBIENT_HELP),
    samples_per_voxel: Optional[int] = typer.Option(None, "--samples-per-voxel", help=SAMPLES_HELP + " (default: 4)"),
    from_transient: Optional[Path] = typer.Option(
        None, "--from-transient",
        help="instead of a scene, measure the light of this transient store (an imported render, for example) "
             "with the --rig's PMD sensor, modulation, laser source, ambient light and noise (h = C i); the "
             "geometry is the transient's, so calibrate with --rig OUTPUT (docs/import.md)"),
    signal_electrons: Optional[float] = typer.Option(
        None, "--signal-electrons",
        help="with --from-transient: mean signal electrons per wall sample per frame (sets the brightness; "
             "default: the transient's own units when they are electrons, else 800, about the paper rig's "
             "letters scene)"),
    output: Path = typer.Option(..., "-o", "--output", help=OUTPUT_HELP),
    no_verify: bool = typer.Option(False, "--no-verify", metavar="", help=NO_VERIFY_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help=OVERWRITE_HELP),
):
    """Simulate a noisy PMD capture (DN per pixel, frequency and phase) with ground truth."""
    from nlospipe.cli.display import RichProgress, console
    from nlospipe.errors import SettingsError
    from nlospipe.stages.simulate import write_capture, write_capture_from_transient

    if from_transient is not None:
        if scene is not None or samples_per_voxel is not None:
            raise SettingsError("--from-transient measures a transient store: do not pass --scene or "
                                "--samples-per-voxel with it")
        try:
            path = write_capture_from_transient(load_rig_option(rig), from_transient, frames, seed, output, ambient,
                                                signal_electrons, overwrite, RichProgress())
        except SettingsError as exc:
            raise SettingsError(with_flag_names(str(exc), {"frames": "--frames"}, leading_only=True)) from None
        console.print(f"wrote capture store {path} (light of {from_transient}); calibrate it with --rig {path}")
        return
    if signal_electrons is not None:
        raise SettingsError("--signal-electrons applies with --from-transient only")
    settings = _scene_settings(scene or "letters", frames, seed, ambient,
                               4 if samples_per_voxel is None else samples_per_voxel)
    from nlospipe.rig.geometry import time_window_note

    loaded = load_rig_option(rig)
    note = time_window_note(loaded)
    if note:
        console.print(note, markup=False)
    path = write_capture(loaded, settings, output, overwrite, RichProgress())
    console.print(f"wrote capture store {path}")


@app.command("calibration")
@user_errors
def calibration(
    rig: Path = typer.Option(..., "--rig", help=RIG_HELP),
    frames: int = typer.Option(500, "--frames", help=FRAMES_HELP),
    seed: int = typer.Option(0, "--seed", help=SEED_HELP),
    ambient: bool = typer.Option(True, "--ambient/--no-ambient", metavar="", help=AMBIENT_HELP),
    output: Path = typer.Option(..., "-o", "--output", help=OUTPUT_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help=OVERWRITE_HELP),
):
    """Simulate the calibration capture: a delay sweep (one delay per time bin, ns) of a directly lit wall patch."""
    from nlospipe.cli.display import RichProgress, console
    from nlospipe.errors import SettingsError
    from nlospipe.stages.simulate import write_calibration_capture

    try:
        path = write_calibration_capture(load_rig_option(rig), frames, seed, output, ambient, overwrite,
                                         RichProgress())
    except SettingsError as exc:
        raise SettingsError(with_flag_names(str(exc), {"frames": "--frames"}, leading_only=True)) from None
    console.print(f"wrote calibration_capture store {path}")


@app.command("transient")
@user_errors
def transient(
    rig: Path = typer.Option(..., "--rig", help=RIG_HELP),
    scene: str = typer.Option("letters", "--scene", help=SCENE_HELP),
    seed: int = typer.Option(0, "--seed", help="random seed of the surface sampling (the transient is noise-free)"),
    samples_per_voxel: int = typer.Option(4, "--samples-per-voxel", help=SAMPLES_HELP),
    output: Path = typer.Option(..., "-o", "--output", help=OUTPUT_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help=OVERWRITE_HELP),
):
    """Write the exact, noise-free transient (electrons per frame per time bin) of a scene."""
    from nlospipe.cli.display import RichProgress, console
    from nlospipe.stages.simulate import write_true_transient

    # frames and ambient do not enter an exact transient; the store records neither (write_true_transient)
    settings = _scene_settings(scene, 1, seed, False, samples_per_voxel)
    path = write_true_transient(load_rig_option(rig), settings, output, overwrite, RichProgress())
    console.print(f"wrote transient store {path}")


@app.command("correlation")
@user_errors
def correlation(
    rig: Path = typer.Option(..., "--rig", help=RIG_HELP),
    output: Path = typer.Option(..., "-o", "--output", help=OUTPUT_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help=OVERWRITE_HELP),
):
    """Write the simulator's exact correlation matrix C (DN per electron) as a calibration store."""
    from nlospipe.cli.display import console
    from nlospipe.stages.simulate import write_true_calibration

    path = write_true_calibration(load_rig_option(rig), output, overwrite)
    console.print(f"wrote calibration store {path}")


@app.command("target")
@user_errors
def target(
    rig: Path = typer.Option(..., "--rig", help=RIG_HELP),
    output: Path = typer.Option(..., "-o", "--output", help="folder for the images, geometry.toml and truth.npz"),
    rows: int = typer.Option(5, "--rows", help="dots per column of the grid"),
    cols: int = typer.Option(7, "--cols", help="dots per row of the grid"),
    fill: float = typer.Option(0.6, "--fill", help="fraction of the view's width the grid spans"),
    views: int = typer.Option(3, "--views", help="extra images of the board tilted towards the camera"),
    noise: float = typer.Option(0.01, "--noise", help="image noise (board 0.9, dots 0.1)"),
    seed: int = typer.Option(0, "--seed", help=SEED_HELP),
    perturb: bool = typer.Option(True, "--perturb/--exact", metavar="",
                                 help="true camera = the rig's perturbed slightly, or exact"),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help="write into a non-empty folder"),
):
    """Synthetic images of a dot-grid target on the wall (and the laser spot) for calibrate --geometry."""
    from nlospipe.cli.display import console
    from nlospipe.errors import SettingsError
    from nlospipe.stages.target_images import TargetImageSettings, write_target_images

    try:
        settings = TargetImageSettings(rows, cols, fill, views, noise, seed, perturb)
    except ValueError as exc:
        raise SettingsError(with_flag_names(str(exc), {name: f"--{name}" for name in ("rows", "cols", "fill", "views",
                                                                                    "noise", "seed")},
                                            leading_only=True)) from exc
    files = write_target_images(load_rig_option(rig), output, settings, overwrite)
    spot = "spot.tif" if files["spot_in_view"] else "no spot image (the rig's laser spot is outside the view)"
    console.print(f"wrote wall.tif, {files['views']} view(s), {spot}, geometry.toml and truth.npz to {output}")
