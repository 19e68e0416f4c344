"""``nlospipe cache list|clean``: the operator cache (docs/reconstruct.md, "Operator cache")."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from nlospipe.cli.common import user_errors

app = typer.Typer(help="Show and prune the operator cache (cached sparse P matrices, 0.1-2 GB each).",
                  no_args_is_help=True)

DIRS_HELP = ("cache folders (default: $NLOSPIPE_CACHE, ~/.cache/nlospipe/operators, ./operators and every "
             "operators/ folder under ./run)")


def _dirs(folders: Optional[list[Path]]) -> list[Path]:
    from nlospipe.errors import NlosError
    from nlospipe.reconstruction.operator_cache import default_dirs

    if not folders:
        return default_dirs()
    missing = [str(f) for f in folders if not Path(f).is_dir()]
    if missing:
        raise NlosError(f"not a folder: {', '.join(missing)}")
    return [Path(f) for f in folders]


def _age(seconds: float) -> str:
    if seconds < 3600:
        return f"{seconds / 60:.0f} min"
    if seconds < 172_800:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86_400:.1f} days"


@app.command("list")
@user_errors
def list_cache(folders: Optional[list[Path]] = typer.Argument(None, help=DIRS_HELP)):
    """List cached operators (size in MB, age since last written) and temporaries of interrupted writes."""
    from rich.table import Table

    from nlospipe.cli.display import console
    from nlospipe.reconstruction.operator_cache import list_entries

    dirs = _dirs(folders)
    entries = list_entries(dirs)
    if not entries:
        from nlospipe.reconstruction.operator_cache import default_dirs_text

        searched = ", ".join(map(str, dirs)) if folders else default_dirs_text()
        console.print(f"no cached operators in {searched}")
        return
    table = Table(title="operator cache")
    for column in ("path", "kind", "MB", "age", "detail"):
        table.add_column(column, overflow="fold")
    for e in entries:
        table.add_row(str(e.path), e.kind, f"{e.bytes / 1e6:.1f}", _age(e.age_s), e.detail)
    console.print(table)
    total = sum(e.bytes for e in entries)
    console.print(f"{len(entries)} entries, {total / 1e6:.1f} MB")


@app.command("clean")
@user_errors
def clean_cache(
    folders: Optional[list[Path]] = typer.Argument(None, help=DIRS_HELP),
    older_than: Optional[float] = typer.Option(None, "--older-than",
                                               help="also remove operators not written for this many days"),
    everything: bool = typer.Option(False, "--all", metavar="",
                                    help="remove every cached operator (they are rebuilt on demand)"),
):
    """Remove temporaries left by interrupted writes (older than an hour) and damaged entries; with
    --older-than DAYS or --all also cached operators."""
    from nlospipe.cli.common import with_flag_names
    from nlospipe.cli.display import console
    from nlospipe.errors import SettingsError
    from nlospipe.reconstruction.operator_cache import clean

    try:
        removed = clean(_dirs(folders), older_than, everything)
    except SettingsError as exc:
        raise SettingsError(with_flag_names(str(exc), {"older_than_days": "--older-than"}, leading_only=True)) from None
    for e in removed:
        console.print(f"removed {e.kind} {e.path} ({e.bytes / 1e6:.1f} MB)")
    console.print(f"removed {len(removed)} entries, {sum(e.bytes for e in removed) / 1e6:.1f} MB")
