"""The command line run in-process for tests: ``invoke(*args)`` (typer's CliRunner), with
``result.text`` the whole output on one line (rich wraps messages at the terminal width)."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from nlospipe.cli import app

REPO = Path(__file__).resolve().parents[1]
SMALL_RIG = REPO / "calib" / "rigs" / "small.toml"
_runner = CliRunner()


def invoke(*args):
    result = _runner.invoke(app, [str(a) for a in args])
    result.text = " ".join(result.output.split())
    return result
