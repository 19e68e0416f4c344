"""Error messages reach the user whole: bracketed words are text, not rich markup."""

import pytest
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
    from pathlib import Path

    import pytest

    from nlospipe.errors import SettingsError
    from nlospipe.forward.wall_patches import valid_pixels, wall_patches
    from nlospipe.rig.config import load_rig

    rig = load_rig(Path(__file__).resolve().parents[2] / "calib" / "rigs" / "paper.toml")
    pixel_index, points, normals = valid_pixels(rig)
    with pytest.raises(SettingsError, match="--pixel-bin 1000"):
        wall_patches(rig, pixel_index, points, normals, 1000)
    assert wall_patches(rig, pixel_index, points, normals, 7).count > 1


@pytest.fixture(scope="module")
def small_capture(tmp_path_factory):
    """A 2-frame capture of the small rig and its exact correlation matrix."""
    from cli_runner import SMALL_RIG, invoke

    folder = tmp_path_factory.mktemp("messages")
    capture, calibration = folder / "c.zarr", folder / "cal.zarr"
    assert invoke("simulate", "capture", "--rig", SMALL_RIG, "--frames", "2", "-o", capture).exit_code == 0
    assert invoke("simulate", "correlation", "--rig", SMALL_RIG, "-o", calibration).exit_code == 0
    return capture, calibration


def test_settings_refusals_name_the_flag_not_the_field(tmp_path, small_capture):
    """Regression (issue 11): prefactor --iterations 0 was a traceback; reconstruct --tv -1 said tv_weight."""
    from nlospipe.cli import app

    runner = CliRunner()
    capture, calibration = small_capture
    result = runner.invoke(app, ["prefactor", str(capture), "--calibration", str(calibration), "-o",
                                 str(tmp_path / "t.zarr"), "--method", "heide2013", "--iterations", "0"])
    text = " ".join(result.output.split())
    assert result.exit_code == 1 and "Traceback" not in text
    assert "--iterations: 0 is out of range (must be >= 1)" in text
    result = runner.invoke(app, ["reconstruct", str(capture), "--calibration", str(calibration), "-o",
                                 str(tmp_path / "v.zarr"), "--tv", "-1"])
    text = " ".join(result.output.split())
    assert result.exit_code == 1 and "--tv: -1.0 is out of range (must be >= 0.0)" in text and "tv_weight" not in text


def test_a_hopeless_grid_is_refused_before_the_support_pass(tmp_path, small_capture):
    """Regression (issue 11): --voxel-size 0.002 on the small rig ran 895 s before its memory refusal."""
    import time

    from nlospipe.cli import app

    runner = CliRunner()
    capture, calibration = small_capture
    t0 = time.perf_counter()
    result = runner.invoke(app, ["reconstruct", str(capture), "--calibration", str(calibration), "-o",
                                 str(tmp_path / "v.zarr"), "--voxel-size", "0.002"])
    text = " ".join(result.output.split())
    assert result.exit_code == 1 and "far above --max-memory 8 GB" in text
    assert time.perf_counter() - t0 < 30


@pytest.mark.parametrize("command", [["reconstruct"], ["capture"], ["prefactor"], ["calibrate"], ["render"], ["info"],
                                     ["simulate", "capture"], ["export", "tal"], ["cache", "clean"], ["bench"]])
def test_flags_show_no_type_placeholder(command):
    """Regression (issue 11 item 9): on/off flags showed a '<bool>' placeholder as if they took a value."""
    from nlospipe.cli import app

    result = CliRunner().invoke(app, [*command, "--help"], terminal_width=200)
    lines = [line for line in result.output.splitlines() if "<bool>" in line and "--help" not in line]
    assert result.exit_code == 0 and not lines, lines


def test_short_version_flag_and_shell_completion(monkeypatch):
    import typer.completion

    from nlospipe import __version__
    from nlospipe.cli import app

    runner = CliRunner()
    for flag in ("-V", "--version"):
        result = runner.invoke(app, [flag])
        assert result.exit_code == 0 and result.output.strip() == f"nlospipe {__version__}"
    # --show-completion takes no value: typer detects the parent shell, which fails in a process
    # started without one (a detached job), so the test names bash itself
    monkeypatch.setattr(typer.completion, "_get_shell_name", lambda: "bash")
    result = runner.invoke(app, ["--show-completion"], prog_name="nlospipe")
    assert result.exit_code == 0 and "_nlospipe_completion" in result.output and "complete" in result.output


def test_bracketed_words_survive_in_help_texts():
    """The help is rendered as rich markup: a [bracketed] word in it was dropped (--sim-fault's
    syntax, the [default: ...] notes a walkthrough found missing)."""
    from nlospipe.cli import app

    runner = CliRunner()
    capture = " ".join(runner.invoke(app, ["capture", "--help"], env={"COLUMNS": "200"}).output.split())
    assert "KIND[@AT][xCOUNT]" in capture
    simulate = " ".join(runner.invoke(app, ["simulate", "capture", "--help"], env={"COLUMNS": "200"}).output.split())
    assert "(default: letters)" in simulate and "(default: 4)" in simulate
