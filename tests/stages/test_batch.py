"""``nlospipe batch`` on a local Dask cluster: a small manifest, reruns, a failing capture."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from cli_runner import SMALL_RIG, invoke

from nlospipe.errors import NlosError, SettingsError
from nlospipe.stages.batch import load_manifest

RIG = SMALL_RIG


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("batch")
    for scene in ("letters", "mirror"):
        assert invoke("simulate", "capture", "--rig", RIG, "--scene", scene, "--frames", "2",
                      "-o", folder / f"{scene}.zarr").exit_code == 0
    assert invoke("simulate", "correlation", "--rig", RIG, "-o", folder / "cal.zarr").exit_code == 0
    return folder


MANIFEST = """
output_dir = "out"
stages = ["prefactor", "reconstruct", "evaluate"]
calibration = "cal.zarr"
[settings.reconstruct]
max_iter = 2
irl1_rounds = 1
{captures}
"""


def write(folder: Path, captures: str, name="m.toml") -> Path:
    path = folder / name
    path.write_text(MANIFEST.format(captures=captures))
    return path


def summary(folder: Path) -> dict:
    return json.loads((folder / "out" / "batch.json").read_text())["captures"]


def test_a_manifest_runs_every_capture_builds_the_operator_once_and_reruns_nothing(folder):
    shutil.rmtree(folder / "out", ignore_errors=True)
    manifest = write(folder, '[[captures]]\ninput = "letters.zarr"\n[[captures]]\ninput = "mirror.zarr"\n')
    result = invoke("batch", manifest, "--workers", "2")
    assert result.exit_code == 0, result.output
    runs = summary(folder)
    assert {name: [r["status"] for r in rs] for name, rs in runs.items()} == \
        {"letters": ["done"] * 3, "mirror": ["done"] * 3}
    assert len(list((folder / "out" / "operators").glob("P-*.zarr"))) == 1      # one geometry, one operator
    assert json.loads((folder / "out" / "letters" / "metrics.json").read_text())["occupied_columns"] > 0
    result = invoke("batch", manifest, "--workers", "1")
    assert result.exit_code == 0 and all(r["status"] == "skipped" for rs in summary(folder).values() for r in rs)
    # a changed setting reruns that stage and the ones after it, not the ones before
    manifest.write_text(manifest.read_text().replace("max_iter = 2", "max_iter = 3"))
    assert invoke("batch", manifest, "--workers", "1").exit_code == 0
    assert [r["status"] for r in summary(folder)["letters"]] == ["skipped", "done", "done"]


def test_a_failing_capture_does_not_stop_the_others(folder):
    shutil.rmtree(folder / "out", ignore_errors=True)
    broken = folder / "broken.zarr"
    shutil.rmtree(broken, ignore_errors=True)
    shutil.copytree(folder / "letters.zarr", broken)
    (broken / "zarr.json").write_text("{")
    manifest = write(folder, '[[captures]]\ninput = "mirror.zarr"\n[[captures]]\ninput = "broken.zarr"\n', "f.toml")
    with pytest.raises(NlosError, match="damaged"):        # an unreadable input is found while planning
        load_manifest(manifest)
    (broken / "zarr.json").write_text((folder / "letters.zarr" / "zarr.json").read_text())
    chunk = next(p for p in sorted((broken / "measurements").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(b"garbage")
    result = invoke("batch", manifest, "--workers", "2")
    assert result.exit_code == 1 and "Traceback" not in result.output
    runs = summary(folder)
    assert [r["status"] for r in runs["mirror"]] == ["done"] * 3
    assert [r["status"] for r in runs["broken"]] == ["failed", "not run", "not run"]
    assert "damaged" in runs["broken"][0]["message"]


def test_manifest_mistakes_are_refused_with_their_key(folder):
    for text, message in (("nonsense = 1\n[[captures]]\ninput = 'letters.zarr'", "unknown key"),
                          ("stages = ['paint']\n[[captures]]\ninput = 'letters.zarr'", "choose from"),
                          ("[[captures]]\ninput = 'nowhere.zarr'", "does not exist"),
                          ("calibration = 'cal.zarr'\n[[captures]]\ninput = 'letters.zarr'\n"
                           "[[captures]]\ninput = 'letters.zarr'", "two captures"),
                          ("", "names no [[captures]]"),
                          # batch's own options: an 'output' here sent a volume onto an existing store
                          ("stages = ['reconstruct']\n[settings.reconstruct]\noutput = 'other.zarr'\n[[captures]]\n"
                           "input = 'letters.zarr'", "output: batch sets this itself"),
                          ("output_dir = 3\n[[captures]]\ninput = 'letters.zarr'", "output_dir = 3 must be a path"),
                          ("stages = 'reconstruct'\n[[captures]]\ninput = 'letters.zarr'", "must be a list of stage"),
                          ("stages = ['reconstruct', 'reconstruct']\n[[captures]]\ninput = 'letters.zarr'",
                           "a stage is listed twice"),
                          ("[settings]\nreconstruct = 5\n[[captures]]\ninput = 'letters.zarr'", "give a table"),
                          ("stages = ['reconstruct']\n[settings.render]\nthreshold = 0.2\n[[captures]]\n"
                           "input = 'letters.zarr'", "the stage is not in stages"),
                          ("captures = 'x'", "must be a list of [[captures]]"),
                          ("[[captures]]\ninput = 'letters.zarr'\ntruht = 'x'", "'truht']; a capture has 'input'"),
                          ("[[captures]]\ninput = 'letters.zarr'\nname = '../../escape'",
                           "must be a plain folder name"),
                          ("[[captures]]\ninput = 'letters.zarr'\ncalibration = 5",
                           "calibration = 5 must be a string")):
        path = folder / "bad.toml"
        path.write_text(text)
        with pytest.raises(SettingsError, match=message.replace("[", r"\[")):
            load_manifest(path)


def test_a_setting_the_stage_does_not_take_is_refused_before_any_stage_runs(folder):
    """A typo in a later stage's settings, or a value of the wrong type, stops the batch before
    the earlier stages run (they would take the time, then the late stage would fail), naming
    the section and the option; nothing is written."""
    for section, message in (("[settings.evaluate]\nrelativ = 0.3", "[settings.evaluate]: No such option: --relativ"),
                             ("[settings.render]\nthreshold = 'high'",
                              "[settings.render]: Invalid value for '--threshold'"),
                             ("[settings.prefactor]\nmethod = 'tikhonov'\nlambda = 2",
                              "[settings.prefactor]: No such option: --lambda")):
        path = folder / "late-typo.toml"
        path.write_text(f'output_dir = "late"\nstages = ["prefactor", "reconstruct", "render", "evaluate"]\n'
                        f'calibration = "cal.zarr"\n{section}\n[[captures]]\ninput = "letters.zarr"\n')
        result = invoke("batch", path, "--workers", "1")
        assert result.exit_code == 1, result.output
        assert message in " ".join(result.output.split()), result.output
        assert not (folder / "late").exists()


def test_path_settings_are_read_relative_to_the_manifest(folder, tmp_path, monkeypatch):
    """evaluate's --against (a path in [settings.evaluate]) is resolved against the manifest's
    folder, as the manifest's other paths are, whatever the shell's folder."""
    path = folder / "against.toml"
    path.write_text('stages = ["reconstruct", "evaluate"]\ncalibration = "cal.zarr"\n'
                    '[settings.evaluate]\nagainst = "out/letters/volume.zarr"\n[[captures]]\ninput = "letters.zarr"\n')
    monkeypatch.chdir(tmp_path)
    tasks, _ = load_manifest(path)
    args = next(step.args for step in tasks[0].steps if step.stage == "evaluate")
    assert args[args.index("--against") + 1] == str((folder / "out" / "letters" / "volume.zarr").resolve())


def test_a_figures_folder_missing_a_figure_is_not_finished(tmp_path):
    """A rerun renders again when a figure was deleted since (it skipped render and left it missing)."""
    from nlospipe.stages.batch import Step, _finished, _stamp
    from nlospipe.stages.render import FILES

    figures = tmp_path / "figures"
    figures.mkdir()
    for name in FILES:
        (figures / name).write_text("a figure")
    step = Step("render", ["render", "volume.zarr", "-o", str(figures)], figures, [])
    _stamp(step).write_text(json.dumps({"args": step.args, "input_ids": []}))
    assert _finished(step)
    (figures / "depth_peak.tif").unlink()
    assert not _finished(step)
