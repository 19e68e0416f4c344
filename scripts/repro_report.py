"""The table and figures of ``make repro``: each experiment of the paper's section 6 against its claim.

Usage (``make repro`` runs it after the stages; see the Makefile and docs/reproductions.md):

    .venv/bin/python scripts/repro_report.py run/repro [--docs docs]

Reads ``<repro>/<experiment>/{capture.zarr, volume.zarr, metrics.json}`` and
``<repro>/validation.json``; writes ``<repro>/<experiment>/figure.png`` (ground-truth depth, depth
of the strongest peak, expected depth, albedo), ``<repro>/reproductions.md`` and, with ``--docs DIR``,
``DIR/reproductions.md`` and small copies of the figures in ``DIR/reproductions/``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from nlospipe.grid import VoxelGrid
from nlospipe.reconstruction.metrics import GOOD_DEPTH_M
from nlospipe.reconstruction.surface import surface_maps, volume_detection
from nlospipe.scenes.stored_truth import truth_for
from nlospipe.stores.store import open_store

EXPERIMENTS = {
    "letters": "Figs. 1 and 8: the L and the F, 0.75 m apart in depth (10 frames, room light on)",
    "letters_dark": "Figs. 5 and 6: the same with the room light off",
    "letters_500": "Fig. 7: the same averaged over 500 frames",
    "mirror": "Sec. 6.4 (supplement): a compact strong reflector",
    "albedo": "Fig. 3: a flat board with a 3 x 3 checker of albedo 0.9 / 0.3",
    "albedo_depth": "Fig. 4: boards of albedo 0.9, 0.6, 0.3 at three depths",
}


def _maps(folder: Path):
    volume = open_store(folder / "volume.zarr", "volume")
    capture = open_store(folder / "capture.zarr")
    grid = VoxelGrid.from_dict(volume.metadata["grid"])
    maps = surface_maps(volume.array("volume"), grid, *volume_detection(volume))
    return maps, truth_for(capture, grid), grid


def _group_recall(maps, truth, mask) -> float:
    good = maps.detected & mask & (np.abs(maps.peak_depth_m - truth["depth_m"]) <= GOOD_DEPTH_M)
    return float(good.sum() / mask.sum()) if mask.any() else float("nan")


def letter_gap(folder: Path) -> tuple[float, float]:
    """The recovered and the true depth gap between the two letters (m): medians of the detected
    peak depths and of the true depths over each letter's columns (split at the truth's mid depth)."""
    maps, truth, _ = _maps(folder)
    depth = truth["depth_m"]
    occupied = np.isfinite(depth)
    middle = 0.5 * (np.nanmin(depth) + np.nanmax(depth))
    near, far = occupied & (depth < middle), occupied & (depth >= middle)
    found_near, found_far = near & maps.detected, far & maps.detected
    true_gap = float(np.median(depth[far]) - np.median(depth[near]))
    if not found_near.any() or not found_far.any():
        return float("nan"), true_gap
    return float(np.median(maps.peak_depth_m[found_far]) - np.median(maps.peak_depth_m[found_near])), true_gap


def board_recalls(folder: Path) -> dict[float, float]:
    """Recall at 10 cm over the columns of each board, keyed by its true albedo."""
    maps, truth, _ = _maps(folder)
    albedo = np.round(truth["albedo"], 2)
    occupied = np.isfinite(truth["depth_m"])
    return {float(a): _group_recall(maps, truth, occupied & (albedo == a)) for a in sorted(set(albedo[occupied]))}


def figure(folder: Path, title: str, out: Path, dpi: int = 80) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps, truth, grid = _maps(folder)
    x, y, z = grid.axes
    extent = (x[0] - grid.voxel_size[0] / 2, x[-1] + grid.voxel_size[0] / 2,
              y[0] - grid.voxel_size[1] / 2, y[-1] + grid.voxel_size[1] / 2)
    peak = np.where(maps.detected, maps.peak_depth_m, np.nan)
    albedo = np.where(maps.detected, maps.albedo, np.nan)
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.4))
    cmap = matplotlib.colormaps["viridis"].copy()
    cmap.set_bad("0.6")
    for ax, data, label in ((axes[0], truth["depth_m"], "ground truth depth (m)"),
                            (axes[1], peak, "depth of the strongest peak (m)"),
                            (axes[2], maps.expected_depth_m, "expected depth (m)"),
                            (axes[3], albedo, "albedo x coverage")):
        limits = (float(z[0]), float(z[-1])) if "depth" in label else (None, None)
        shown = ax.imshow(np.ma.masked_invalid(data), origin="lower", extent=extent, cmap=cmap,
                          vmin=limits[0], vmax=limits[1])
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("x (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        fig.colorbar(shown, ax=ax, fraction=0.046)
    axes[0].set_ylabel("y (m)", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)


def rows(repro: Path) -> list[tuple[str, str, str, str, str]]:
    """(experiment, quantity, ours, the paper's, met) for every claim."""
    metrics = {name: json.loads((repro / name / "metrics.json").read_text())
               for name in EXPERIMENTS if (repro / name / "metrics.json").exists()}
    out = []

    def row(name, quantity, ours, paper, met):
        out.append((name, quantity, ours, paper, {True: "met", False: "not met", None: "-"}[met]))

    if "letters" in metrics:
        m = metrics["letters"]
        edge = m.get("edge_error_m")
        row("letters", "lateral edge error", f"{edge:.3f} m" if edge is not None else "-", "about +-5 cm",
            None if edge is None else edge <= 0.05)
        within = m.get("within_15cm")
        row("letters", "occupied columns within 15 cm in depth", f"{within:.2f}" if within is not None else "-",
            "about +-15 cm on diffuse targets", None if within is None else within >= 0.9)
        gap, true_gap = letter_gap(repro / "letters")
        row("letters", f"depth gap between the letters (true {true_gap:.2f} m)",
            f"{gap:.2f} m" if np.isfinite(gap) else "a letter not detected", "0.6 m for 0.75 m",
            bool(np.isfinite(gap) and abs(gap - true_gap) <= 0.15))
        row("letters", "recall at 10 cm / false positives", f"{m['recall_10cm']:.2f} / {m['false_positive_rate']:.2f}",
            "both letters recognisable (Fig. 8)", m["recall_10cm"] >= 0.9 and m["false_positive_rate"] <= 0.05)
    if "letters" in metrics and "letters_dark" in metrics:
        on, off = metrics["letters"], metrics["letters_dark"]
        drop = off["recall_10cm"] - on["recall_10cm"]
        row("letters_dark", "recall at 10 cm, light off / on", f"{off['recall_10cm']:.2f} / {on['recall_10cm']:.2f}",
            "only a minor effect", abs(drop) <= 0.1)
    if "letters" in metrics and "letters_500" in metrics:
        ten, many = metrics["letters"], metrics["letters_500"]
        row("letters_500", "recall at 10 cm, 500 / 10 frames",
            f"{many['recall_10cm']:.2f} / {ten['recall_10cm']:.2f}", "a reasonable reconstruction with 10",
            ten["recall_10cm"] >= 0.8 * many["recall_10cm"] and ten["recall_10cm"] > 0)
    if "mirror" in metrics:
        m = metrics["mirror"]
        median = m.get("depth_median_m")
        row("mirror", "median depth error", f"{median:.3f} m" if median is not None else "nothing detected",
            "below 5 cm (about +-2 cm)", None if median is None else median < 0.05)
    if "albedo" in metrics:
        m = metrics["albedo"]
        p90 = m.get("depth_p90_m")
        row("albedo", "90th percentile depth error (a flat board)", f"{p90:.3f} m" if p90 is not None else "-",
            "an essentially flat geometry", None if p90 is None else p90 <= 0.15)
        err = m.get("albedo_rel_error")
        row("albedo", "albedo error (one global scale)", f"{err:.2f}" if err is not None else "-",
            "the checker visible (no number)", None)
    if "albedo_depth" in metrics:
        recalls = board_recalls(repro / "albedo_depth")
        text = ", ".join(f"{a:g}: {r:.2f}" for a, r in sorted(recalls.items(), reverse=True))
        dark = recalls.get(min(recalls), float("nan")) if recalls else float("nan")
        row("albedo_depth", "recall at 10 cm per board (albedo: recall)", text,
            "the dark front board not recovered", None)
        row("albedo_depth", "the dark board recovered (recall >= 0.5)", f"{dark:.2f}", "no (the paper's limit)",
            bool(dark >= 0.5))
    validation = repro / "validation.json"
    if validation.exists():
        data = json.loads(validation.read_text())
        for r in data.get("rows", []):
            if r.get("config") != "default":
                continue
            m = r["metrics"]
            row(f"validation {r['scene']}", "recall at 10 cm / false positives (issue 13 target 0.9 / 0.05)",
                f"{m['recall_10cm']:.2f} / {m['false_positive_rate']:.3f}", "- (not in the paper)",
                m["recall_10cm"] >= 0.9 and m["false_positive_rate"] <= 0.05)
        if data.get("skipped"):
            row("validation", "independent renders", "skipped", data["skipped"], None)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("repro", type=Path)
    parser.add_argument("--docs", type=Path, default=None)
    args = parser.parse_args()
    figures = []
    for name, title in EXPERIMENTS.items():
        folder = args.repro / name
        if (folder / "volume.zarr").exists():
            figure(folder, f"{name}: {title}", folder / "figure.png")
            figures.append(name)
    table = ["| experiment | quantity | ours | the paper | met |", "|---|---|---|---|---|"]
    table += [f"| {' | '.join(r)} |" for r in rows(args.repro)]
    text = "\n".join(table) + "\n"
    (args.repro / "reproductions.md").write_text(text)
    print(text)
    if args.docs is not None:
        pictures = args.docs / "reproductions"
        pictures.mkdir(parents=True, exist_ok=True)
        for name in figures:
            figure(args.repro / name, f"{name}: {EXPERIMENTS[name]}", pictures / f"{name}.png", dpi=50)
        doc = args.docs / "reproductions.md"
        head = doc.read_text().split("<!-- table -->")[0] if doc.exists() else "# Reproductions\n\n"
        body = "\n".join(f"![{name}](reproductions/{name}.png)" for name in figures)
        doc.write_text(head + "<!-- table -->\n" + text + "\n" + body + "\n")


if __name__ == "__main__":
    main()
