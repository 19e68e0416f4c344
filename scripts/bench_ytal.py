"""Optional peer benchmark: y-tal's backprojection (bp) and filtered backprojection (fbp) on the
validation set, scored the way ``nlospipe bench validation`` scores our volumes.

y-tal is GPL-3: this script runs in its own process and its own virtual environment, and the
nlospipe package never imports it (nor does this script import nlospipe). Set-up, once (the
byte-compilation as ``make setup`` does for ``.venv``, so that neither tool compiles its sources
at each start where ``PYTHONDONTWRITEBYTECODE`` is set):

    python3 -m venv .venv-ytal && .venv-ytal/bin/pip install y-tal==0.20.0
    .venv-ytal/bin/python -m compileall -q .venv-ytal/lib
    .venv-ytal/bin/python scripts/bench_ytal.py [../shared/validation] [-o run/bench-ytal.json] [--scenes S,..]

``nlospipe bench validation`` runs this script itself, one scene at a time after that scene's
configurations, where ``.venv-ytal`` exists (or ``--ytal-python`` names an interpreter).

Volume: 5 cm voxels over the paper rig's box (x -1.25..0.25, y -0.75..0.75, z 1.5..3.5 m), all
wall points; fbp with the phasor-field filter of wavelength 4 voxels (the validation README's
setting). Each volume is read per (x, y) column: its peak value and the depth of the peak.
Scores: recall at 10 cm over the occupied columns and the false-positive rate over the empty
ones (the truth at each column centre from the nearest truth sample), with nlospipe's relative
default detection (0.2 of the 99th percentile of the column peaks) and at the oracle threshold
that maximises recall minus false positives.

Timing: each scene and method runs in a fresh process (as nlospipe's bench runs each of its
configurations), which times its first reconstruction (``seconds``: cold, y-tal's first-call
set-up included, as a command-line run pays it) and a second one in the same process
(``seconds_warm``); reading the HDF5 file is not timed. Prints one line per scene and method.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SCENES = ("boards", "tilted", "sphere", "letters")
LO, HI, VOXEL = np.array([-1.25, -0.75, 1.5]), np.array([0.25, 0.75, 3.5]), 0.05


def truth_columns(path: Path, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    truth = np.load(path)
    ix = np.abs(truth["x_m"][None, :] - xs[:, None]).argmin(axis=1)
    iy = np.abs(truth["y_m"][None, :] - ys[:, None]).argmin(axis=1)
    return truth["depth_m"][np.ix_(iy, ix)]  # (y, x)


def scores(peak: np.ndarray, depth: np.ndarray, truth: np.ndarray) -> dict:
    occupied = np.isfinite(truth)
    good = occupied & (np.abs(depth - truth) <= 0.10)

    def at(level):
        detected = peak >= level
        return float((detected & good).sum() / occupied.sum()), float(detected[~occupied].mean())

    recall, false_rate = at(0.2 * np.percentile(peak, 99))
    best = max((at(level) for level in np.linspace(0, peak.max(), 101)[1:]), key=lambda rf: rf[0] - rf[1])
    return {"recall_10cm": recall, "false_positive_rate": false_rate,
            "oracle_recall_10cm": best[0], "oracle_false_positive_rate": best[1]}


def solve(tal, data, volume, method: str) -> np.ndarray:
    """One reconstruction with y-tal: ``|bp|`` or ``|fbp|`` (phasor-field filter of wavelength 4 voxels),
    (nx, ny, nz)."""
    from tal.enums import VolumeFormat

    if method == "bp":
        result = tal.reconstruct.bp.solve(data, volume_xyz=volume, volume_format=VolumeFormat.X_Y_Z_3, progress=False)
    else:
        result = tal.reconstruct.fbp.solve(data, wl_mean=4 * VOXEL, wl_sigma=4 * VOXEL / np.sqrt(2), volume_xyz=volume,
                                           volume_format=VolumeFormat.X_Y_Z_3, progress=False)
    return np.abs(np.asarray(result))


def one(folder: Path, scene: str, method: str) -> dict:
    """One scene and method in this (fresh) process: the first call's wall time (``seconds``, cold:
    what a command-line run pays, y-tal's first-call set-up included), a second call's
    (``seconds_warm``), and the scores of the first volume. Reading the file is not timed."""
    import tal

    volume = tal.reconstruct.get_volume_min_max_resolution(LO, HI, VOXEL)  # (nx, ny, nz, 3)
    xs, ys, zs = volume[:, 0, 0, 0], volume[0, :, 0, 1], volume[0, 0, :, 2]
    data = tal.io.read_capture(str(folder / f"{scene}.hdf5"))
    truth = truth_columns(folder / f"{scene}.truth.npz", xs, ys)
    start = time.perf_counter()
    magnitude = solve(tal, data, volume, method)
    cold = time.perf_counter() - start
    start = time.perf_counter()
    solve(tal, data, volume, method)
    warm = time.perf_counter() - start
    peak = magnitude.max(axis=2).T  # (y, x)
    depth = zs[magnitude.argmax(axis=2)].T
    return {"scene": scene, "method": method, "seconds": cold, "seconds_warm": warm, **scores(peak, depth, truth)}


def main() -> None:
    parser = argparse.ArgumentParser(description="y-tal bp and fbp on the validation set")
    parser.add_argument("folder", nargs="?", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared" / "validation")
    parser.add_argument("-o", "--output", type=Path, default=None)
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scenes (default: all four)")
    parser.add_argument("--one", nargs=2, metavar=("SCENE", "METHOD"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:  # the child: one JSON line on stdout
        print(json.dumps(one(args.folder, *args.one)), flush=True)
        return
    rows = []
    for scene in (s.strip() for s in args.scenes.split(",") if s.strip()):
        for method in ("bp", "fbp"):
            # each in a fresh process, as nlospipe's bench runs each of its configurations
            child = subprocess.run([sys.executable, __file__, str(args.folder), "--one", scene, method],
                                   capture_output=True, text=True)
            if child.returncode != 0:  # the child's own message, last line last (the bench shows that one)
                sys.stderr.write(child.stderr)
                cause = (child.stderr.strip().splitlines() or [f"exit status {child.returncode}"])[-1]
                raise SystemExit(f"y-tal failed on {scene} {method}: {cause}")
            row = json.loads(child.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"{scene:8s} {method:4s} {row['seconds']:6.1f} s (warm {row['seconds_warm']:.1f} s)  recall "
                  f"{row['recall_10cm']:.2f} false pos {row['false_positive_rate']:.3f}  oracle "
                  f"{row['oracle_recall_10cm']:.2f} / {row['oracle_false_positive_rate']:.3f}", flush=True)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
