"""``nlospipe evaluate``: a volume against the ground truth (and, optionally, another volume)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from nlospipe.cli.common import NO_VERIFY_HELP, RELATIVE_HELP, THRESHOLD_HELP, check_detection, user_errors


@user_errors
def evaluate(
    volume: Path = typer.Argument(..., help="volume store"),
    truth: Path = typer.Option(..., "--truth", help="simulated capture or transient store with ground truth"),
    threshold: float = typer.Option(None, "--threshold", help=THRESHOLD_HELP),
    relative: float = typer.Option(None, "--relative", help=RELATIVE_HELP),
    as_json: bool = typer.Option(False, "--json", metavar="", help="print the metrics as one JSON object"),
    against: Path = typer.Option(None, "--against", help="another volume store on the same columns (e.g. the joint "
                                 "reconstruction): also report the median depth difference (m) where both detect"),
    no_verify: bool = typer.Option(False, "--no-verify", metavar="", help=NO_VERIFY_HELP),
):
    """Compare a volume with the ground truth: depth error (m), detection, edges, albedo."""
    from rich.table import Table

    from nlospipe.cli.display import console
    from nlospipe.stages.evaluate import evaluate as run

    check_detection(threshold, relative)
    metrics = run(volume, truth, threshold, against, relative)
    # warnings go to stderr (the console's), also with --json, whose object alone goes to stdout
    if metrics.get("truth_is_the_input") is False:
        console.print(f"[yellow]warning[/]: {str(volume)!r} was not reconstructed from {str(truth)!r} (nor from a "
                      f"store made from it); its scene may be another, and then so are these metrics")
    if metrics.get("against_is_from_the_truth") is False:
        console.print(f"[yellow]warning[/]: {str(against)!r} was not reconstructed from {str(truth)!r} (nor from a "
                      f"store made from it); the agreement compares it with another scene's volume")
    if metrics.get("detected_columns") == 0:
        advice = ("lower --relative" if threshold is None and relative is not None else
                  "lower --threshold, or read the volume relative to itself with --relative 0.2")
        console.print(f"warning: no column reaches the detection threshold ({metrics['threshold']:.4g}): the depth "
                      f"map is empty and the depth metrics are undefined; {advice}")
    if as_json:
        typer.echo(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                               for k, v in metrics.items()}))
        return
    table = Table(title=f"{volume} against {truth}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in metrics.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
