"""``make repro-quick`` (the small rig) on two experiments: the stages run, the report has its rows,
and a second make finds everything up to date (the targets are incremental)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.skipif(shutil.which("make") is None or not (REPO / ".venv" / "bin" / "nlospipe").exists(),
                    reason="needs make and the .venv that 'make setup' creates")
def test_repro_quick_runs_reports_and_is_incremental(tmp_path):
    args = ["make", "-C", str(REPO), "repro-quick", f"RUN={tmp_path}", "EXPERIMENTS=letters albedo"]
    done = subprocess.run(args, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    table = (tmp_path / "repro-quick" / "reproductions.md").read_text()
    assert "| letters | lateral edge error |" in table and "| albedo | 90th percentile depth error" in table
    assert (tmp_path / "repro-quick" / "letters" / "figure.png").stat().st_size > 1000
    quiet = subprocess.run(["make", "-C", str(REPO), "-q", f"REPRO={tmp_path}/repro-quick",
                            "REPRO_RIG=calib/rigs/small.toml", "EXPERIMENTS=letters albedo",
                            *(f"{tmp_path}/repro-quick/{e}/metrics.json" for e in ("letters", "albedo"))])
    assert quiet.returncode == 0          # up to date: nothing would be recomputed
