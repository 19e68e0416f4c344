"""The ``nlospipe`` command line: one thin typer command per pipeline stage.

Commands import their heavy dependencies inside the function body, so ``nlospipe --help``
starts fast and ``capture`` never loads the solver stack.
"""

from __future__ import annotations

import typer

from nlospipe import __version__
from nlospipe.cli import batch as _batch
from nlospipe.cli import bench as _bench
from nlospipe.cli import cache as _cache
from nlospipe.cli import calibrate as _calibrate
from nlospipe.cli import capture as _capture
from nlospipe.cli import evaluate as _evaluate
from nlospipe.cli import info as _info
from nlospipe.cli import interchange as _interchange
from nlospipe.cli import prefactor as _prefactor
from nlospipe.cli import reconstruct as _reconstruct
from nlospipe.cli import render as _render
from nlospipe.cli import simulate as _simulate

app = typer.Typer(
    name="nlospipe",
    help="See around corners with a PMD time-of-flight camera (Heide et al., Diffuse Mirrors, CVPR 2014). "
         "Units: metres, nanoseconds, MHz, degrees; stores are zarr 3 folders.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=True,  # --install-completion / --show-completion (bash, zsh, fish, PowerShell)
)
app.add_typer(_simulate.app, name="simulate")
app.add_typer(_interchange.import_app, name="import")
app.add_typer(_interchange.export_app, name="export")
app.add_typer(_cache.app, name="cache")
app.command("reconstruct")(_reconstruct.reconstruct)
app.command("render")(_render.render)
app.command("evaluate")(_evaluate.evaluate)
app.command("info")(_info.info)
app.command("bench")(_bench.bench)
app.command("batch")(_batch.batch)
app.command("capture")(_capture.capture)
app.command("calibrate")(_calibrate.calibrate)
app.command("prefactor")(_prefactor.prefactor)


def _version(value: bool):
    if value:
        typer.echo(f"nlospipe {__version__}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", "-V", metavar="", callback=_version, is_eager=True,
                                       help="print the version and exit")):
    """nlospipe: non-line-of-sight reconstruction pipeline."""


def main() -> None:
    """Console-script entry point. SIGTERM (``timeout``, ``kill``, a batch scheduler stopping a
    worker) is turned into the same clean stop as Ctrl-C: partial stores stay resumable and marked,
    temporary folders and locks go, and the command exits with 143 (Ctrl-C: 130)."""
    import os
    import signal
    import sys

    from nlospipe.errors import PARENT_PID_VARIABLE, Terminated

    def terminate(signum, frame):
        raise Terminated()

    signal.signal(signal.SIGTERM, terminate)
    parent = os.environ.get(PARENT_PID_VARIABLE)
    if parent and sys.platform.startswith("linux"):  # SIGTERM when the parent (a batch worker) dies
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
        if parent.isdigit() and os.getppid() != int(parent):  # it died before prctl took effect
            raise SystemExit(143)
    app()
