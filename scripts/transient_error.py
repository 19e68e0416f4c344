"""Compare pre-factored transient stores with the simulated truth they carry (truth/transient).

Usage: python scripts/transient_error.py TRANSIENT.zarr [...]

Per store, over the pixels that were not masked:
  rel_l2      ||i - i_true||_F / ||i_true||_F                         (all bins, all pixels)
  rel_l2_blur the same after blurring both with a Gaussian of the laser pulse (FWHM from the rig)
  peak_ns     median |t_peak(i) - t_peak(i_true)| over pixels, ns (time of the largest bin)
  sum_ratio   median over pixels of sum_t i / sum_t i_true (total intensity)
and the method, its relative residual, chi^2 per measurement, solve seconds and convergence.
"""

from __future__ import annotations

import sys

import numpy as np
from scipy.ndimage import gaussian_filter1d

from nlospipe.stores.store import open_store


def metrics(path: str) -> dict:
    store = open_store(path, "transient")
    est = store.array("transient").astype(np.float64)
    truth = store.array("truth/transient").astype(np.float64)
    keep = ~store.array("masked") if store.has("masked") else np.ones(len(est), bool)
    est, truth = est[keep], truth[keep]
    time_ns = store.array("time_ns")
    step = float(np.median(np.diff(time_ns)))
    sigma_bins = store.rig["laser"]["pulse_fwhm_ns"] / 2.3548 / step
    blur_e, blur_t = gaussian_filter1d(est, sigma_bins, axis=1), gaussian_filter1d(truth, sigma_bins, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = est.sum(axis=1) / truth.sum(axis=1)
    meta = store.metadata
    return {
        "store": path,
        "method": meta.get("method"),
        "rel_l2": float(np.linalg.norm(est - truth) / np.linalg.norm(truth)),
        "rel_l2_blur": float(np.linalg.norm(blur_e - blur_t) / np.linalg.norm(blur_t)),
        "peak_ns": float(np.median(np.abs(time_ns[est.argmax(axis=1)] - time_ns[truth.argmax(axis=1)]))),
        "sum_ratio": float(np.nanmedian(ratio)),
        "residual": meta.get("relative_residual"),
        "chi2": meta.get("chi2_per_measurement"),
        "seconds": meta.get("seconds_solve"),
        "converged": meta.get("converged"),
    }


if __name__ == "__main__":
    print("| store | method | rel. L2 error | rel. L2, pulse-blurred | peak time error (ns, median) | "
          "total-intensity ratio (median) | relative residual | chi2 / measurement | solve time (s) | converged |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for p in sys.argv[1:]:
        m = metrics(p)
        print(f"| {m['store']} | {m['method']} | {m['rel_l2']:.3f} | {m['rel_l2_blur']:.3f} | {m['peak_ns']:.2f} | "
              f"{m['sum_ratio']:.3f} | {m['residual']:.3f} | {m['chi2']:.3f} | {m['seconds']:.2f} | {m['converged']} |")
