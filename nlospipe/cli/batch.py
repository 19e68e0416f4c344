"""``nlospipe batch``: run the stages over the captures of a manifest on Dask (docs/batch.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from nlospipe.cli.common import user_errors


def check_stage_arguments(tasks) -> None:
    """Parse every step's command line as its stage's command would, before anything runs: an
    unknown setting name or a value of the wrong type in ``[settings.STAGE]`` is refused now, not
    when the stage is reached after hours of earlier ones. (Ranges and combinations are checked
    by the stage itself when it runs.)"""
    from typer.main import get_command

    from nlospipe.cli import app
    from nlospipe.errors import SettingsError

    commands = get_command(app).commands
    checked = set()
    for task in tasks:
        for step in task.steps:
            stage, *args = step.args
            flags = tuple(a for a in args if a.startswith("--"))
            if (stage, flags) in checked:  # the captures of a manifest share their settings
                continue
            checked.add((stage, flags))
            try:
                commands[stage].make_context(stage, list(args))
            except typer.TyperException as exc:  # typer's own click: its usage errors derive from this
                message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
                raise SettingsError(f"manifest [settings.{stage}]: {message} (capture {task.name!r}; "
                                    f"a setting is the stage's option without the leading '--', with '_' for "
                                    f"'-': max_iter = 30; see 'nlospipe {stage} --help')") from None


@user_errors
def batch(
    manifest: Path = typer.Argument(..., help="manifest (TOML): captures, stages and their settings (docs/batch.md)"),
    scheduler: Optional[str] = typer.Option(None, "--scheduler",
                                            help="address of a running Dask scheduler, tcp://HOST:PORT (default: "
                                                 "a local cluster)"),
    workers: int = typer.Option(2, "--workers", help="local cluster: worker processes (one thread each)"),
    json_path: Optional[Path] = typer.Option(None, "--json", help="summary as JSON (default: OUTPUT_DIR/batch.json)"),
):
    """Run the manifest's stages (prefactor -> reconstruct -> render by default; evaluate when listed) for every
    capture of MANIFEST, captures in parallel.

    A rerun skips stages whose inputs and settings are unchanged; a failed capture does not stop the others."""
    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from nlospipe.cli.display import console
    from nlospipe.stages.batch import load_manifest, run_batch

    tasks, plan = load_manifest(manifest)
    check_stage_arguments(tasks)
    console.print(f"batch: {len(tasks)} captures x stages {', '.join(plan['stages'])}; outputs in "
                  f"{plan['output_dir']}, operator cache {plan['cache_dir']}")
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.fields[status]}"))
    with Progress(*columns, console=console, disable=not console.is_terminal) as bars:
        ids = {t.name: bars.add_task(t.name, total=len(t.steps), status="queued") for t in tasks}

        def report(name, result):
            bars.update(ids[name], advance=1, status=f"{result['stage']} {result['status']}")
            if not console.is_terminal:
                console.print(f"{name}: {result['stage']} {result['status']} ({result['seconds']:.1f} s)"
                              + (f": {result['message']}" if result["status"] == "failed" else ""), markup=False)

        try:
            summary = run_batch(tasks, scheduler, workers, report)
        except KeyboardInterrupt as exc:
            from nlospipe.errors import Terminated

            stopped = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"
            console.print(f"[bold red]{stopped}[/]: the stages that finished are kept (each wrote its stamp); the "
                          f"stage that was running left its previous output as it was. Run the same batch again to "
                          f"continue")
            raise typer.Exit(143 if isinstance(exc, Terminated) else 130) from None
    table = Table(title=f"nlospipe batch: {len(tasks)} captures on {summary['workers']} worker(s), "
                        f"{summary['seconds']:.1f} s")
    for column in ("capture", *plan["stages"], "seconds", "message"):
        table.add_column(column, overflow="fold")
    failed = 0
    for name, results in summary["captures"].items():
        by_stage = {r["stage"]: r for r in results}
        messages = [f"{r['stage']}: {r['message']}" for r in results if r["status"] in ("failed", "not run")]
        failed += any(r["status"] == "failed" for r in results)
        table.add_row(name, *(by_stage.get(s, {}).get("status", "-") for s in plan["stages"]),
                      f"{sum(r['seconds'] for r in results):.1f}", escape("; ".join(messages)))  # "[camera]" is text
    console.print(table)
    out = json_path or Path(plan["output_dir"]) / "batch.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(plan | summary, indent=1))
    console.print(f"summary written to {out}")
    if failed:
        raise typer.Exit(1)
