#!/usr/bin/env bash
# The whole pipeline on the simulated paper rig: simulate -> reconstruct -> render -> evaluate.
# Usage: scripts/demo.sh NLOSPIPE RUN_DIR   (make demo passes .venv/bin/nlospipe and run/)
set -euo pipefail
NLOSPIPE=${1:-nlospipe}
RUN=${2:-run}
RIG=calib/rigs/paper.toml
mkdir -p "$RUN"
"$NLOSPIPE" simulate capture --rig "$RIG" --scene letters --frames 10 --seed 0 -o "$RUN/capture.zarr" --overwrite
"$NLOSPIPE" simulate correlation --rig "$RIG" -o "$RUN/calib.zarr" --overwrite
"$NLOSPIPE" reconstruct "$RUN/capture.zarr" --calibration "$RUN/calib.zarr" -o "$RUN/volume.zarr" --overwrite
"$NLOSPIPE" render "$RUN/volume.zarr" -o "$RUN/figures" --overwrite
"$NLOSPIPE" evaluate "$RUN/volume.zarr" --truth "$RUN/capture.zarr"
echo "figures in $RUN/figures"
