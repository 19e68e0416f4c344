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


def test_reconstruct_refuses_nonsense_sizes(tmp_path):
    from nlospipe.cli import app

    runner = CliRunner()
    result = runner.invoke(app, ["reconstruct", str(tmp_path / "none.zarr"), "-o", str(tmp_path / "v.zarr"),
                                 "--max-memory", "-1"])
    assert result.exit_code == 1 and "--max-memory" in result.output


def test_a_pixel_bin_larger_than_half_the_image_is_refused():
    import pytest

    from nlospipe.errors import SettingsError
    from nlospipe.rig.config import load_rig
    from nlospipe.stages import model
    from pathlib import Path

    rig = load_rig(Path(__file__).resolve().parents[2] / "calib" / "rigs" / "paper.toml")
    pixel_index, points, normals = model.valid_pixels(rig)
    with pytest.raises(SettingsError, match="--pixel-bin 1000"):
        model.wall_patches(rig, pixel_index, points, normals, 1000)
    assert model.wall_patches(rig, pixel_index, points, normals, 7).count > 1
