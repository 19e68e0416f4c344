#!/usr/bin/env bash
# The whole pipeline on the simulated paper rig:
#   simulate capture + calibration sweep -> calibrate -> prefactor -> reconstruct -> render -> evaluate
# Usage: scripts/demo.sh NLOSPIPE RUN_DIR   (make demo passes .venv/bin/nlospipe and run/)
# Measured: 94 s on a 2-core Xeon once .venv exists (2026-12-16, session 7; the README says more; the
# independent render at the end adds a few seconds).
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
# how well the 10-frame capture tells the letters from lateral changes of them, in its own noise, and
# how well the truth and the volume fit it (docs/reconstruct.md, "PMD captures"); run by the Python
# of the environment NLOSPIPE is installed in, and skipped where that is not found
NLOSPIPE_PATH="$(command -v "$NLOSPIPE" || true)"
PYTHON="$(dirname "$(readlink -f "${NLOSPIPE_PATH:-/nonexistent}")")/python"
if [ -n "$NLOSPIPE_PATH" ] && "$PYTHON" -c "import nlospipe" 2>/dev/null; then
  "$PYTHON" "$(dirname "$0")/lateral_information.py" "$RUN/capture.zarr" --calibration "$RUN/calib.zarr" \
    --volume "$RUN/volume.zarr" --json "$RUN/figures/lateral_information.json"
else
  echo "skipped scripts/lateral_information.py: no Python with nlospipe beside $NLOSPIPE"
fi
# pre-factored: recover the transient first (Tikhonov), then ||L (A P v - i)|| with A the i-step's stored
# time response and L the metric of its noise (docs/reconstruct.md); compared with the joint volume above
"$NLOSPIPE" prefactor "$RUN/capture.zarr" --calibration "$RUN/calib.zarr" -o "$RUN/transient.zarr" --method tikhonov --overwrite
"$NLOSPIPE" reconstruct "$RUN/transient.zarr" -o "$RUN/volume-prefactored.zarr" --overwrite
"$NLOSPIPE" render "$RUN/volume-prefactored.zarr" -o "$RUN/figures-prefactored" --overwrite
"$NLOSPIPE" evaluate "$RUN/volume-prefactored.zarr" --truth "$RUN/capture.zarr" --against "$RUN/volume.zarr"
echo "figures in $RUN/figures and $RUN/figures-prefactored"
# light transport we did not compute: an independent render (Mitsuba 3 + mitransient) of two block
# letters, when the validation set lies beside the checkout (../shared/validation; docs/import.md)
VALIDATION="$(cd "$(dirname "$0")/.." && pwd)/../shared/validation"
if [ -f "$VALIDATION/letters.hdf5" ]; then
  "$NLOSPIPE" import tal "$VALIDATION/letters.hdf5" -o "$RUN/render-letters.zarr" --volume=-1.25,-0.75,1.5,0.25,0.75,3.5 \
    --voxel-size 0.05 --truth "$VALIDATION/letters.truth.npz" --overwrite
  "$NLOSPIPE" reconstruct "$RUN/render-letters.zarr" -o "$RUN/volume-render-letters.zarr" --overwrite
  "$NLOSPIPE" render "$RUN/volume-render-letters.zarr" -o "$RUN/figures-render-letters" --overwrite
  "$NLOSPIPE" evaluate "$RUN/volume-render-letters.zarr" --truth "$RUN/render-letters.zarr"
  echo "figures of the independent render in $RUN/figures-render-letters"
else
  echo "skipped the independent render: no validation set at $VALIDATION"
fi
