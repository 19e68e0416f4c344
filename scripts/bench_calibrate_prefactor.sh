#!/usr/bin/env bash
# Measured numbers of docs/calibration.md and docs/prefactor.md on the simulated paper rig.
# Usage: scripts/bench_calibrate_prefactor.sh NLOSPIPE PYTHON RUN_DIR
#   (from the repository root, e.g. scripts/bench_calibrate_prefactor.sh .venv/bin/nlospipe .venv/bin/python run/bench)
# Runs one heavy job at a time: about 5 minutes on 2 cores.
set -euo pipefail
NLOSPIPE=${1:-nlospipe}
PYTHON=${2:-python}
RUN=${3:-run/bench}
RIG=calib/rigs/paper.toml
mkdir -p "$RUN"
timed() { local start=$(date +%s.%N); "$@"; echo "  [$(echo "$(date +%s.%N) - $start" | bc) s wall] $*" >&2; }

timed "$NLOSPIPE" simulate calibration --rig "$RIG" --frames 500 --seed 0 -o "$RUN/calib-capture.zarr" --overwrite
timed "$NLOSPIPE" calibrate "$RUN/calib-capture.zarr" --rig "$RIG" -o "$RUN/calib.zarr" --overwrite
timed "$NLOSPIPE" calibrate "$RUN/calib-capture.zarr" --rig "$RIG" -o "$RUN/calib-harmonic.zarr" --model harmonic --overwrite
timed "$NLOSPIPE" simulate correlation --rig "$RIG" -o "$RUN/calib-exact.zarr" --overwrite
"$PYTHON" - "$RUN" "$RIG" <<'PY'
import sys
import numpy as np
from nlospipe.rig.config import load_rig
from nlospipe.simulator.rig_sim import true_correlation_matrix
from nlospipe.stores.store import open_store
run, rig = sys.argv[1], load_rig(sys.argv[2])
truth = true_correlation_matrix(rig)
for name in ("calib", "calib-harmonic"):
    store = open_store(f"{run}/{name}.zarr")
    c = store.array("correlation").astype(np.float64)
    full = np.linalg.norm(c - truth) / np.linalg.norm(truth)
    inner = np.linalg.norm((c - truth)[:, 1:-1]) / np.linalg.norm(truth[:, 1:-1])
    print(f"{name}: relative Frobenius error {full:.4%} (without the first and last bin {inner:.4%}), "
          f"condition number {store.metadata['condition_number']:.4g}, rejected rows {len(store.metadata['rejected_rows'])}")
s = np.linalg.svd(truth, compute_uv=False)
print(f"true C: condition number {s[0] / s[-1]:.4g}")
PY
for frames in 10 500; do
  timed "$NLOSPIPE" simulate capture --rig "$RIG" --scene letters --frames "$frames" --seed 0 -o "$RUN/capture-$frames.zarr" --overwrite
  for method in tikhonov lin2014 heide2013; do
    timed "$NLOSPIPE" prefactor "$RUN/capture-$frames.zarr" --calibration "$RUN/calib.zarr" \
      -o "$RUN/transient-$frames-$method.zarr" --method "$method" --overwrite
  done
done
timed "$NLOSPIPE" prefactor "$RUN/capture-10.zarr" --calibration "$RUN/calib-exact.zarr" \
  -o "$RUN/transient-10-tikhonov-exactC.zarr" --method tikhonov --overwrite
timed "$NLOSPIPE" prefactor "$RUN/capture-10.zarr" --calibration "$RUN/calib.zarr" \
  -o "$RUN/transient-10-heide2013-200it.zarr" --method heide2013 --iterations 200 --overwrite
"$PYTHON" scripts/transient_error.py "$RUN"/transient-*.zarr
