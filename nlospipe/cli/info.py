"""``nlospipe info``: summarise and validate a store."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from nlospipe.cli.common import user_errors


@user_errors
def info(
    store: Path = typer.Argument(..., help="store folder to summarise and validate"),
    quick: bool = typer.Option(False, "--quick", metavar="", help="skip re-reading the arrays for the checksum"),
    as_json: bool = typer.Option(False, "--json", metavar="", help="print the provenance record as JSON"),
):
    """Print a readable summary of STORE and validate it (kind, schema, arrays, content checksum)."""
    from rich.console import Console
    from rich.table import Table

    console = Console(highlight=False)  # the summary is the command's output: stdout, so it can be piped
    from nlospipe.stores.store import open_store

    opened = open_store(store, verify=not quick, allow_partial=True)
    record = opened.record
    if as_json:
        typer.echo(json.dumps(record, indent=2))
        return
    state = "complete" if record.get("complete") else "[yellow]partial[/]"
    console.print(f"[bold]{opened.path}[/]: {record['kind']} store, schema v{record['schema_version']}, {state}")
    progress = (record.get("metadata") or {}).get("progress")
    if not record.get("complete") and isinstance(progress, dict) and opened.has(str(progress.get("array"))):
        done = opened.array(str(progress["array"]))
        console.print(f"  [yellow]partial[/]: {int(done.sum())} of {done.size} {progress.get('axis', 'slices')} "
                      f"slices written; continue the command that wrote it with --resume")
    from rich.markup import escape

    from nlospipe.stores.store import leftovers

    for other, why in leftovers(opened.path):
        console.print(f"  [yellow]left beside it[/]: {escape(str(other))}: {escape(why)}")
    console.print(f"  id {record['id']}, written {record['created']} by nlospipe {record['package_version']}")
    if record.get("command"):
        console.print(f"  command: {record['command']}")
    if record.get("rig"):
        console.print(f"  rig: {record['rig'].get('name')}")
    for key, value in (record.get("settings") or {}).items():
        console.print(f"  setting {key} = {shown_value(value)}")
    for ref in record.get("inputs") or []:
        console.print(f"  input {ref['kind']} {ref['path']} (id {ref['id'][:8]}, {str(ref['checksum'])[:19]}...)")
    convergence = (record.get("metadata") or {}).get("convergence")
    if isinstance(convergence, dict):
        console.print(f"  convergence: {convergence.get('solver')}, {convergence.get('iterations')} iterations, "
                      f"{'converged' if convergence.get('converged') else 'stopped at its iteration limit'}, "
                      f"relative data residual {convergence.get('relative_residual', float('nan')):.3f}")
    model_info = (record.get("metadata") or {}).get("model")
    if isinstance(model_info, dict) and model_info.get("noise_model"):
        console.print(f"  noise model: {model_info['noise_model']}")
    orientation = model_info.get("orientation") if isinstance(model_info, dict) else None
    if isinstance(orientation, dict) and "skipped" in orientation:
        console.print(f"  orientation pass skipped ({orientation['skipped']}); the convergence above is the first "
                      f"solve's")
    elif isinstance(orientation, dict):
        band = (f", on {orientation['band_voxels']} of {orientation['first_voxels']} voxels (the band around the first "
                f"surface)" if "band_voxels" in orientation else "")
        console.print(f"  orientation pass: {orientation.get('sloped_columns')} columns tilted (mean |dz/dx| "
                      f"{orientation.get('mean_abs_slope_x', float('nan')):.2f}, |dz/dy| "
                      f"{orientation.get('mean_abs_slope_y', float('nan')):.2f}), facets of "
                      f"{orientation.get('facet_samples')} x {orientation.get('facet_samples')} samples{band}; the "
                      f"convergence above is the solve on facets")
        dome = orientation.get("dome")
        if isinstance(dome, dict) and dome.get("tried"):
            kept = "the dome's slopes kept" if dome.get("kept") else "the plane fit's slopes kept"
            how = (f"stopped at iteration {dome['stopped_at']}" if dome.get("stopped_at") else
                   f"residual {dome.get('residual', float('nan')):.4f} against the plane fit's "
                   f"{dome.get('plane_residual', float('nan')):.4f}")
            console.print(f"  slopes: {orientation.get('slopes', 'plane')}; a convex dome over each object was tried "
                          f"({how}): {kept}")
    sessions = (record.get("metadata") or {}).get("sessions")
    if isinstance(sessions, list) and sessions and isinstance(sessions[-1], dict):
        last = sessions[-1]
        console.print(f"  sessions: {len(sessions)}; the last began {last.get('started')}, outcome "
                      f"{last.get('outcome', 'still running or killed')}, {last.get('retries', 0)} device retries")
    if record["kind"] == "capture" and opened.has("saturated") and opened.has("valid"):
        valid = opened.array("valid")
        hit = opened.array("saturated").reshape(*valid.shape, -1).any(axis=-1) & valid
        console.print(f"  saturated pixels: {int(hit.sum())} of {int(valid.sum())} valid (left out by prefactor and "
                      f"reconstruct)")
    for key, value in (record.get("metadata") or {}).items():
        if key in ("convergence", "sessions", "progress"):
            continue
        if not isinstance(value, (dict, list)) or len(json.dumps(value)) < 100:
            console.print(f"  {key}: {shown_value(value)}")
    table = Table(title="arrays", show_lines=False)
    for column in ("name", "shape", "dtype", "axes", "units"):
        table.add_column(column, overflow="fold")  # whole names even at 80 columns
    calibrated = bool((record.get("metadata") or {}).get("calibrated_units", True))
    for name in opened.array_names():
        node = opened.group[name]
        attrs = dict(node.attrs)
        table.add_row(name, " x ".join(map(str, node.shape)), str(node.dtype), ", ".join(attrs.get("axes", [])),
                      shown_units(str(attrs.get("units", "")), calibrated))
    console.print(table)
    if quick:
        console.print("checksum not verified (--quick)")
    elif not record.get("complete") and record.get("checksum") is None:
        console.print("checksum not verified: a partial store gets its checksum when it is complete")
    else:
        console.print("checksum verified")


def shown_value(value):
    """A setting or metadata value as ``info`` prints it: floats to 6 significant digits (also in
    lists and short mappings), everything else as it is."""
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return "[" + ", ".join(str(shown_value(v)) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k!r}: {shown_value(v)}" for k, v in value.items()) + "}"
    return value


def shown_units(units: str, calibrated: bool) -> str:
    """An array's units as ``info`` shows them: the schema's, except that intensities and albedos
    of data in arbitrary units (an import) say so rather than name electrons."""
    if calibrated or not any(word in units for word in ("electrons", "albedo")):
        return units
    return f"the input's arbitrary units ({units} on a calibrated rig)"
