"""``nlospipe import tal`` and ``nlospipe export tal``: y-tal capture files <-> transient stores."""

from __future__ import annotations

from pathlib import Path

import typer

from nlospipe.cli.common import NO_VERIFY_HELP, OUTPUT_HELP, OVERWRITE_HELP, user_errors

import_app = typer.Typer(help="Convert other tools' files into nlospipe stores (docs/import.md).",
                         no_args_is_help=True)
export_app = typer.Typer(help="Write nlospipe stores in other tools' file formats (docs/import.md).",
                         no_args_is_help=True)

VOLUME_HELP = ("hidden-volume box MINX,MINY,MINZ,MAXX,MAXY,MAXZ in metres, world frame of the file "
               "(e.g. -1.25,-0.75,1.5,0.25,0.75,3.5)")
VOXEL_HELP = "voxel edge of the volume grid, metres"
TRUTH_HELP = ("ground truth .npz: x_m, y_m (sample centres, m), depth_m (metres from the wall z = 0, NaN: "
              "empty) and albedo, both indexed (y, x); written on the volume grid's columns for 'nlospipe evaluate'")
TIME_STEP_HELP = ("bin width of the store's time axis in ns (total path time); default: the file's "
                  "delta_t / c; must not be finer")


def parse_volume(text: str) -> tuple[float, ...]:
    """``"a,b,c,d,e,f"`` -> six floats; a :class:`SettingsError` naming --volume otherwise."""
    from nlospipe.errors import SettingsError

    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise SettingsError(f"--volume {text!r}: expected 6 numbers MINX,MINY,MINZ,MAXX,MAXY,MAXZ (metres)") from None
    if len(values) != 6:
        raise SettingsError(f"--volume {text!r}: expected 6 numbers MINX,MINY,MINZ,MAXX,MAXY,MAXZ, got {len(values)}")
    return values


@import_app.command("tal")
@user_errors
def import_tal(
    file: Path = typer.Argument(..., help="y-tal capture (HDF5, H_format T_Sx_Sy or T_Si, one laser spot)"),
    output: Path = typer.Option(..., "-o", "--output", help=OUTPUT_HELP),
    volume: str = typer.Option(..., "--volume", help=VOLUME_HELP),
    voxel_size: float = typer.Option(..., "--voxel-size", help=VOXEL_HELP),
    truth: Path = typer.Option(None, "--truth", help=TRUTH_HELP),
    time_step_ns: float = typer.Option(None, "--time-step-ns", help=TIME_STEP_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help=OVERWRITE_HELP),
):
    """Import a y-tal capture as a transient store: bins moved onto one total-path time axis (ns),
    the rig (wall plane, camera = sensor origin, laser, volume) recorded from the file."""
    from nlospipe.cli.display import console
    from nlospipe.stages.interchange import import_tal as run

    summary = run(file, output, parse_volume(volume), voxel_size, truth, time_step_ns, overwrite)
    layout = (f"{summary.grid_shape[0]} x {summary.grid_shape[1]} grid" if summary.grid_shape
              else "a list (T_Si; reconstruct leaves its points unbinned)")
    nz, ny, nx = summary.volume_shape_zyx
    console.print(f"wrote transient store {summary.path} (scene {summary.scene})")
    console.print(f"  {summary.points} wall points ({layout}), {summary.bins} bins of {summary.time_step_ns:.4f} ns, "
                  f"{summary.time_start_ns:.3f} to {summary.time_stop_ns:.3f} ns of total path time")
    console.print(f"  volume grid {nx} x {ny} x {nz} (x, y, z) voxels of {100 * summary.voxel_size_m:g} cm"
                  + (", with ground truth" if summary.truth else ""))
    if nx * ny * nz > LARGE_GRID_VOXELS:
        console.print(f"  [yellow]note[/]: the grid holds {nx * ny * nz:.3g} voxels; reconstruct refuses grids whose "
                      f"operator would not fit --max-memory, so a coarser --voxel-size is likely needed")
    box = parse_volume(volume)
    sides = [hi - lo for lo, hi in zip(box[:3], box[3:])]
    covered = [n * summary.voxel_size_m for n in (nx, ny, nz)]
    if any(side - cover > 1e-6 for side, cover in zip(sides, covered)):
        console.print("  [yellow]note[/]: the voxel size does not divide the box; the grid covers "
                      + " x ".join(f"{c:.3g}" for c in covered) + " m of the box's "
                      + " x ".join(f"{sd:.3g}" for sd in sides) + " m (x, y, z), centred in it")


LARGE_GRID_VOXELS = 20_000_000
"""Voxels above which the import says the grid is likely too large to reconstruct (the validation
grid at 5 cm has 36 000 cubic voxels, 180 000 with its depth steps)."""


@export_app.command("tal")
@user_errors
def export_tal(
    store: Path = typer.Argument(..., help="transient store to export"),
    output: Path = typer.Option(..., "-o", "--output", help="output y-tal capture file (.hdf5); refused if it "
                                "exists, unless --overwrite"),
    no_verify: bool = typer.Option(False, "--no-verify", metavar="", help=NO_VERIFY_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help="replace an existing file (only after the "
                                   "new one is complete)"),
):
    """Export a transient store as a y-tal capture (HDF5; delta_t and t_start in metres of optical
    path, t_accounts_first_and_last_bounces false)."""
    from nlospipe.cli.display import console
    from nlospipe.stages.interchange import export_tal as run

    summary = run(store, output, overwrite)
    console.print(f"wrote y-tal capture {summary.path}: {summary.points} wall points ({summary.h_format}), "
                  f"{summary.bins} bins of {summary.delta_t_m:g} m from t_start {summary.t_start_m:.4f} m")
