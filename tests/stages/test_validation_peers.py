"""bench validation's peer plumbing: y-tal runs through ``scripts/bench_ytal.py`` in its own
interpreter (never imported), and the time ratios pair cold with cold and warm with warm.

A stand-in interpreter (a shell script) answers as the peer script does, so these run without
y-tal and without ../shared.
"""

from __future__ import annotations

import json
import stat

import pytest
from typer.testing import CliRunner

from nlospipe.cli import app
from nlospipe.errors import NlosError
from nlospipe.stages.validation import PEER_SCRIPT, ValidationResult, run_peer, time_ratios


def _fake_python(tmp_path, body: str):
    path = tmp_path / "python"
    path.write_text("#!/usr/bin/env bash\n" + body)
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def test_run_peer_passes_the_script_folder_scene_and_output_and_reads_its_rows(tmp_path):
    rows = [{"scene": "letters", "method": "bp", "seconds": 4.0, "seconds_warm": 2.0}]
    # the stand-in records its arguments and writes the rows where -o points
    python = _fake_python(tmp_path, f"echo \"$@\" > {tmp_path}/args\n"
                                    f"while [ $# -gt 0 ]; do\n"
                                    f"  if [ \"$1\" = -o ]; then echo '{json.dumps(rows)}' > \"$2\"; fi; shift\n"
                                    f"done\n")
    out = tmp_path / "out"
    out.mkdir()
    assert run_peer(python, "/data/validation", "letters", out) == rows
    args = (tmp_path / "args").read_text().split()
    assert args[:4] == [str(PEER_SCRIPT), "/data/validation", "--scenes", "letters"]
    assert args[4:] == ["-o", str(out / "ytal-letters.json")]


def test_a_failing_peer_is_an_error_that_names_the_scene_and_its_last_message(tmp_path):
    python = _fake_python(tmp_path, "echo 'ModuleNotFoundError: No module named tal' >&2\nexit 1\n")
    with pytest.raises(NlosError, match=r"'sphere'.*No module named tal"):
        run_peer(python, tmp_path, "sphere", tmp_path)
    with pytest.raises(NlosError, match="peer benchmark failed"):
        run_peer(tmp_path / "missing-python", tmp_path, "sphere", tmp_path)


def test_time_ratios_pair_cold_with_cold_and_warm_with_warm():
    result = ValidationResult("machine", "folder")
    result.rows = [{"scene": "letters", "config": "default", "seconds_total": 3.0, "seconds_warm_total": 2.0},
                   {"scene": "letters", "config": "fbp", "seconds_total": 9.0, "seconds_warm_total": None},
                   {"scene": "boards", "config": "default", "seconds_total": 5.0, "seconds_warm_total": 4.0}]
    result.peers = [{"scene": "letters", "method": "bp", "seconds": 6.0, "seconds_warm": 1.0},
                    {"scene": "letters", "method": "fbp", "seconds": 3.0}]
    (ratio,) = time_ratios(result)  # boards has no peer rows: no ratio
    assert ratio["scene"] == "letters"
    assert ratio["ratio_bp"] == pytest.approx(0.5) and ratio["ratio_bp_warm"] == pytest.approx(2.0)
    assert ratio["ratio_fbp"] == pytest.approx(1.0) and ratio["ratio_fbp_warm"] is None


def test_bench_validation_refuses_a_missing_peer_interpreter_and_contradicting_flags(tmp_path):
    runner = CliRunner()
    result = runner.invoke(app, ["bench", "validation", "-o", str(tmp_path), "--ytal-python",
                                 str(tmp_path / "nope")])
    said = " ".join(result.output.split())  # the message as one line (the console wraps it)
    assert result.exit_code == 1 and "--ytal-python" in said and "not a file" in said
    python = _fake_python(tmp_path, "exit 0\n")
    result = runner.invoke(app, ["bench", "validation", "-o", str(tmp_path), "--ytal-python", str(python),
                                 "--no-peers"])
    assert result.exit_code == 1 and "contradict" in " ".join(result.output.split())
    assert not (tmp_path / "validation").exists()
