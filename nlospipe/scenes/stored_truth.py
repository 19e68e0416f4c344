"""The ground truth a store carries (a simulated capture's scene, an import's truth file), on a volume's columns."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nlospipe.errors import NlosError
from nlospipe.grid import VoxelGrid, same_columns
from nlospipe.scenes.truth_file import load_truth_file
from nlospipe.stores.checksum import file_sha256


def truth_for(truth_store, grid: VoxelGrid) -> dict[str, np.ndarray]:
    """Ground truth on ``grid``'s columns: the stored maps if their grid has the same columns, else
    re-derived: for an imported store from the truth file its import read (``settings.truth``; an
    error when that file is gone), for a simulated one from its scene."""
    depth = truth_store.array("truth/depth_m")
    stored = truth_store.metadata.get("grid")
    if depth.shape == grid.shape[1:] and stored is not None and same_columns(VoxelGrid.from_dict(stored), grid):
        return {name: truth_store.array(f"truth/{name}") for name in ("depth_m", "albedo", "coverage")}
    settings = truth_store.settings
    if "truth" in settings:  # imported: its scene name is the file's, not one of our catalogue
        return _imported_truth(truth_store, grid)
    if "scene" not in settings:
        raise NlosError(f"{str(truth_store.path)!r}: its truth grid differs from the volume's and it names no scene")
    from nlospipe.scenes.catalog import build_scene
    from nlospipe.scenes.truth import ground_truth

    volume = truth_store.rig["volume"]
    surfaces = build_scene(settings["scene"], volume["min_corner"], volume["max_corner"], settings.get("seed", 0))
    return ground_truth(surfaces, grid, settings.get("seed", 0))


def _imported_truth(truth_store, grid: VoxelGrid) -> dict[str, np.ndarray]:
    """The truth of an imported store on another grid, from the ``.npz`` its import read."""
    from nlospipe.rig.config import rig_from_dict

    source = truth_store.settings.get("truth")
    if not source or not Path(source).is_file():
        raise NlosError(f"{str(truth_store.path)!r} holds its truth on the grid it was imported with, and the "
                        f"volume's columns differ; the truth file it was imported from ({source!r}) is not there "
                        f"to re-derive it. Reconstruct at the import's voxel size, or import again with "
                        f"--voxel-size and --truth")
    recorded = truth_store.metadata.get("truth_checksum")  # absent in stores imported before session 12
    if recorded is not None:
        if file_sha256(Path(source)) != recorded:
            raise NlosError(f"the truth file {source!r} has changed since {str(truth_store.path)!r} was imported from "
                            f"it (its checksum differs), so the truth it gives may be another scene's; restore it, "
                            f"or import again with --truth")
    return load_truth_file(source, rig_from_dict(truth_store.rig), grid)
