"""nlospipe bench small: the smoke test of the benchmark (it measures; the test checks it ran and recorded)."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from nlospipe.cli import app
from nlospipe.reconstruction.backprojection import filtered_backprojection
from nlospipe.solvers.linop import MatrixLinop


def test_bench_small_writes_table_json_and_plot(tmp_path):
    result = CliRunner().invoke(app, ["bench", "small", "-o", str(tmp_path), "--scenes", "letters",
                                      "--configs", "full,fbp"])
    assert result.exit_code == 0, result.output
    data = json.loads((tmp_path / "small" / "bench.json").read_text())
    assert {row["config"] for row in data["rows"]} == {"full", "fbp"}
    for row in data["rows"]:
        assert row["seconds_total"] > 0 and row["peak_rss_mb"] > 0 and row["operator_nnz"] > 0
        assert "depth_median_m" in row["metrics"]
    assert data["bandwidth"]["copy_gb_s"] > 0 and data["bandwidth"]["forward_gb_s"] > 0
    assert (tmp_path / "small" / "bench.png").stat().st_size > 0
    assert "median" in result.output


def test_bench_rejects_unknown_workload_and_config(tmp_path):
    runner = CliRunner()
    result = runner.invoke(app, ["bench", "huge", "-o", str(tmp_path)])
    assert result.exit_code == 1 and "unknown workload" in result.output
    result = runner.invoke(app, ["bench", "small", "-o", str(tmp_path), "--configs", "magic"])
    assert result.exit_code == 1 and "--configs" in result.output


def test_filtered_backprojection_is_a_depth_laplacian_of_the_backprojection():
    a = np.eye(12, dtype=np.float32)
    op = MatrixLinop(a, oshape=(12,), ishape=(3, 2, 2))
    data = np.zeros(12, np.float32)
    data[4] = 1.0  # voxel (z=1, y=0, x=0)
    out = filtered_backprojection(op, data)
    expected = np.zeros((3, 2, 2), np.float32)
    expected[1, 0, 0] = 2.0  # 2 v_1 - v_0 - v_2; neighbours go negative and are clipped
    np.testing.assert_array_equal(out, expected)
