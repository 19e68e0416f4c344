#!/usr/bin/env bash
# The whole pipeline on the simulated paper rig:
#   simulate capture + calibration sweep -> calibrate -> prefactor -> reconstruct -> render -> evaluate
# Usage: scripts/demo.sh NLOSPIPE RUN_DIR   (make demo passes .venv/bin/nlospipe and run/)
# About 1.5 minutes on 2 cores once .venv exists (81 s measured on a fresh clone, session 3).
set -euo pipefail
NLOSPIPE=${1:-nlospipe}
RUN=${2:-run}
RIG=calib/rigs/paper.toml
mkdir -p "$RUN"
"$NLOSPIPE" simulate capture --rig "$RIG" --scene letters --frames 10 --seed 0 -o "$RUN/capture.zarr" --overwrite
"$NLOSPIPE" simulate calibration --rig "$RIG" --frames 500 --seed 0 -o "$RUN/calib-capture.zarr" --overwrite
"$NLOSPIPE" calibrate "$RUN/calib-capture.zarr" --rig "$RIG" -o "$RUN/calib.zarr" --overwrite
# joint reconstruction ||C P v - h|| from the raw measurements (the most accurate path here)
"$NLOSPIPE" reconstruct "$RUN/capture.zarr" --calibration "$RUN/calib.zarr" -o "$RUN/volume.zarr" --overwrite
"$NLOSPIPE" render "$RUN/volume.zarr" -o "$RUN/figures" --overwrite
"$NLOSPIPE" evaluate "$RUN/volume.zarr" --truth "$RUN/capture.zarr"
# pre-factored: recover the transient first (Tikhonov), then ||L (A P v - i)|| with A the i-step's stored
# time response and L the metric of its noise (docs/reconstruct.md); compared with the joint volume above
"$NLOSPIPE" prefactor "$RUN/capture.zarr" --calibration "$RUN/calib.zarr" -o "$RUN/transient.zarr" --method tikhonov --overwrite
"$NLOSPIPE" reconstruct "$RUN/transient.zarr" -o "$RUN/volume-prefactored.zarr" --overwrite
"$NLOSPIPE" render "$RUN/volume-prefactored.zarr" -o "$RUN/figures-prefactored" --overwrite
"$NLOSPIPE" evaluate "$RUN/volume-prefactored.zarr" --truth "$RUN/capture.zarr" --against "$RUN/volume.zarr"
echo "figures in $RUN/figures and $RUN/figures-prefactored"
