"""Shared pieces of the CLI commands: error handling and common options."""

from __future__ import annotations

import functools
from pathlib import Path

import typer

from nlospipe.errors import NlosError, Terminated


def user_errors(command):
    """Turn an :class:`NlosError` into ``error: <message>`` on stderr and exit status 1.

    Ctrl-C exits with status 130 and says that no output was written (stores are
    written atomically, so an interrupted command leaves no half-written output).
    """

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        from rich.markup import escape

        from nlospipe.cli.display import console

        if "no_verify" in kwargs:  # the --no-verify option of the commands that read stores
            from nlospipe.stores.store import set_read_verification

            set_read_verification(not kwargs["no_verify"])
        try:
            return command(*args, **kwargs)
        except NlosError as exc:
            console.print(f"[bold red]error:[/] {escape(str(exc))}")  # "[camera]" is text, not markup
            raise typer.Exit(1) from None
        except KeyboardInterrupt as exc:
            stopped = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"
            console.print(f"[bold red]{stopped}[/]: outputs are replaced only when complete, so each is either "
                          f"complete or as it was before")
            raise typer.Exit(143 if isinstance(exc, Terminated) else 130) from None
        except OSError as exc:  # a read or write the stage did not expect to fail (disk full, permissions)
            where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
            console.print(f"[bold red]error:[/] {escape(exc.strerror or str(exc))}{escape(where)}")
            raise typer.Exit(1) from None

    return wrapper


def with_flag_names(message: str, flags: dict[str, str], leading_only: bool = False) -> str:
    """``message`` of a settings class with its field names (``tv_weight``) replaced by the command's
    flags (``--tv``), so a refusal names what the user typed; ``leading_only``: only the field name a
    message starts with (``kernel: ...``, as :func:`nlospipe.strict.check_fields` writes them), for
    settings whose other messages use such words as plain words."""
    import re

    for field, flag in flags.items():
        pattern = rf"^{re.escape(field)}(?=[:\[])" if leading_only else rf"(?<![\w-]){re.escape(field)}(?!\w)"
        message = re.sub(pattern, flag, message)
    return message


def load_rig_option(path: Path):
    """A rig file (TOML), or a store folder whose recorded rig is meant (e.g. a capture made with
    ``simulate capture --from-transient``, whose rig exists only in the store, or a partial capture
    to resume after its rig file changed or moved)."""
    from nlospipe.rig.config import load_rig, rig_from_dict

    if Path(path).is_dir():
        from nlospipe.errors import NlosError
        from nlospipe.stores.store import open_store

        store = open_store(path, allow_partial=True)  # a partial capture's rig was recorded when it began
        if not store.rig:
            raise NlosError(f"store {str(path)!r} records no rig to use as --rig")
        return rig_from_dict(store.rig)
    return load_rig(path)


RIG_HELP = "rig description (TOML), e.g. calib/rigs/paper.toml, or a store whose recorded rig to use"
OUTPUT_HELP = "output store folder (zarr); refused if it exists, unless --overwrite"
NO_VERIFY_HELP = ("do not check each input array against the checksum its store recorded as it is read "
                  "(on by default; a mismatch is refused and names the array)")
OVERWRITE_HELP = "replace an existing output store (only after the new one is complete)"


THRESHOLD_HELP = ("absolute detection threshold on a column's peak value (albedo x covered fraction; a white "
                  "board filling a voxel face reads about 0.8 on a calibrated rig); default 0.1 for volumes in "
                  "calibrated units (PMD rigs)")
RELATIVE_HELP = ("relative detection threshold: a column is detected when its peak value reaches this fraction "
                 "of the volume's reference (the 99th percentile of the column peaks); default 0.2 for volumes "
                 "of data in arbitrary units (imported renders); ignored with --threshold")


def check_detection(threshold: float | None, relative: float | None) -> None:
    """:func:`nlospipe.reconstruction.surface.check_detection` (which the stages also run), before any
    store is opened, with the flags in its message."""
    from nlospipe.errors import SettingsError
    from nlospipe.reconstruction.surface import check_detection as check

    try:
        check(threshold, relative)
    except SettingsError as exc:
        raise SettingsError(with_flag_names(str(exc), {"threshold": "--threshold", "relative": "--relative"},
                                            leading_only=True)) from None
