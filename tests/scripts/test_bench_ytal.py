"""``scripts/bench_ytal.py`` without y-tal: a stand-in ``tal`` package (on PYTHONPATH) answers as
y-tal's API does, so the script's own work is tested: one fresh process per scene and method, a
cold and a warm time each, the volume scored per column, and a failing child named."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bench_ytal.py"

FAKE_TAL = {
    "__init__.py": "from . import enums, io, reconstruct\n",
    "enums.py": "class VolumeFormat:\n    X_Y_Z_3 = 'xyz3'\n",
    "io.py": textwrap.dedent("""
        import os
        def read_capture(path):
            assert os.path.isfile(path), f'Does not exist: {path}'
            return {'path': path, 'pid': os.getpid()}
        """),
    "reconstruct/__init__.py": textwrap.dedent("""
        import numpy as np
        from . import bp, fbp
        def get_volume_min_max_resolution(lo, hi, voxel):
            axes = [np.arange(l + voxel / 2, h, voxel) for l, h in zip(lo, hi)]
            return np.stack(np.meshgrid(*axes, indexing='ij'), axis=-1)
        """),
    # both methods: a faint floor, a bright 4 x 4-column block at depth index 10 (z = 2.025 m) and one
    # bright column where nothing is; each call logs its process id, to tell the processes apart
    "reconstruct/bp.py": textwrap.dedent("""
        import os
        import numpy as np
        def solve(data, volume_xyz, volume_format, progress):
            out = np.full(volume_xyz.shape[:3], 1e-3, np.float32)
            out[3:7, 5:9, 10] = 1.0
            out[20, 20, 30] = 1.0
            with open(os.environ['FAKE_TAL_LOG'], 'a') as log:
                log.write(f"bp {os.getpid()}\\n")
            return out
        """),
    "reconstruct/fbp.py": textwrap.dedent("""
        import os
        import numpy as np
        def solve(data, wl_mean, wl_sigma, volume_xyz, volume_format, progress):
            out = np.full(volume_xyz.shape[:3], -1e-3, np.float32)
            out[3:7, 5:9, 10] = -2.0
            out[20, 20, 30] = -2.0
            with open(os.environ['FAKE_TAL_LOG'], 'a') as log:
                log.write(f"fbp {os.getpid()}\\n")
            return out
        """),
}


def _setup(tmp_path):
    package = tmp_path / "fake" / "tal"
    for name, text in FAKE_TAL.items():
        (package / name).parent.mkdir(parents=True, exist_ok=True)
        (package / name).write_text(text)
    folder = tmp_path / "validation"
    folder.mkdir()
    (folder / "letters.hdf5").write_bytes(b"")
    x = np.arange(-1.225, 0.25, 0.05)
    y = np.arange(-0.725, 0.75, 0.05)
    depth = np.full((y.size, x.size), np.nan)
    depth[5:9, 3:7] = 2.03   # the bright block's columns, 5 mm from its depth
    depth[12, 12] = 2.5      # an occupied column the volume misses
    np.savez(folder / "letters.truth.npz", x_m=x, y_m=y, depth_m=depth)
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "fake"), FAKE_TAL_LOG=str(tmp_path / "calls.log"))
    return folder, env


def test_each_scene_and_method_runs_twice_in_a_fresh_process_and_is_scored(tmp_path):
    folder, env = _setup(tmp_path)
    out = tmp_path / "rows.json"
    done = subprocess.run([sys.executable, str(SCRIPT), str(folder), "--scenes", "letters", "-o", str(out)],
                          env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    rows = json.loads(out.read_text())
    assert [(r["scene"], r["method"]) for r in rows] == [("letters", "bp"), ("letters", "fbp")]
    for row in rows:
        assert row["seconds"] > 0 and row["seconds_warm"] > 0
        assert row["recall_10cm"] == 16 / 17             # the block, at its depth; not the lone column
        assert row["false_positive_rate"] == 1 / 883      # the bright column where nothing is
        assert row["oracle_recall_10cm"] == 16 / 17
    calls = [line.split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert [method for method, _ in calls] == ["bp", "bp", "fbp", "fbp"]   # cold, then warm
    pids = [pid for _, pid in calls]
    assert pids[0] == pids[1] and pids[2] == pids[3] and pids[0] != pids[2] != str(os.getpid())
    assert "letters  bp" in done.stdout and "warm" in done.stdout


def test_a_failing_child_is_named_with_its_own_message(tmp_path):
    folder, env = _setup(tmp_path)
    (folder / "letters.hdf5").unlink()
    done = subprocess.run([sys.executable, str(SCRIPT), str(folder), "--scenes", "letters"], env=env,
                          capture_output=True, text=True)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1].startswith("y-tal failed on letters bp: AssertionError: Does not exist")
