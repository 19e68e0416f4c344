"""Error messages reach the user whole: bracketed words are text, not rich markup."""

import typer
from typer.testing import CliRunner

from nlospipe.cli.common import user_errors
from nlospipe.errors import NlosError


def test_bracketed_words_survive_in_error_messages():
    app = typer.Typer()

    @app.command()
    @user_errors
    def fail():
        raise NlosError("mismatched rig: the [camera] settings of 'a' and 'b' differ; see [docs/rig.md]")

    result = CliRunner().invoke(app, [])
    assert result.exit_code == 1
    assert "the [camera] settings" in result.output and "[docs/rig.md]" in result.output
