"""``evaluate``: compare a reconstructed volume with the ground truth of a simulated capture.

Metrics (columns are the volume grid's (y, x) columns; "occupied" columns hold a true surface
at their centre (for our simulator: covering at least half of them), "empty" columns are all the
others). The headline numbers, as a user sees them with the default detection:

* ``recall_10cm``: fraction of all occupied columns that are detected with their peak depth
  within 10 cm of the truth;
* ``false_positive_rate``: fraction of the empty columns that are detected; the sum of
  ``false_positive_outline_rate`` (those a true surface covers in part, or beside a column it
  covers in part or in whole: the object drawn one column too wide) and
  ``false_positive_far_rate`` (the others: phantom surfaces away from the object);
* ``depth_signed_median_m``: median of ``peak depth - true depth`` over the detected occupied
  columns (a systematic bias shows here; NaN when none is detected).

Further metrics:

* depth error ``|peak depth - true depth|`` over occupied columns: mean, median, 90th
  percentile, fraction within 5 cm and within 15 cm, and the signed mean (bias); all NaN when no
  column is detected (the depth map is empty);
* detection recall: fraction of occupied columns whose confidence reaches the threshold;
  false positives: fraction of empty columns that reach it (and their count);
* lateral edge error: symmetric mean distance (metres) between the boundary columns of
  the true and the detected object masks (each boundary column to the nearest boundary
  column of the other mask);
* albedo error: median of ``|s a - a_true| / a_true`` over occupied, detected columns,
  with the one global scale ``s`` that fits ``a`` to ``a_true`` best in least squares.
"""

from __future__ import annotations

from pathlib import Path

from nlospipe.errors import NlosError
from nlospipe.grid import VoxelGrid, same_columns
from nlospipe.reconstruction.metrics import agreement, compare
from nlospipe.reconstruction.surface import check_detection, volume_detection
from nlospipe.scenes.stored_truth import truth_for
from nlospipe.stores.store import open_store

GEOMETRY_KEYS = {"wall": None, "camera": None, "volume": None, "laser": ("origin", "spot")}
"""What must agree between a volume's rig and its truth's: the wall, camera, hidden-volume box and
the laser's position and spot (not its power or pulse, which a measurement of the same light
transport may change: ``simulate capture --from-transient``)."""


def check_same_scene_geometry(volume_store, truth_store) -> None:
    """Refuse a truth recorded on another rig's geometry than the volume's input."""
    a, b = volume_store.rig or {}, truth_store.rig or {}
    if not a or not b:
        return
    for section, keys in GEOMETRY_KEYS.items():
        sa, sb = a.get(section) or {}, b.get(section) or {}
        if keys is not None:
            sa, sb = {k: sa.get(k) for k in keys}, {k: sb.get(k) for k in keys}
        if sa != sb:
            raise NlosError(f"the truth {str(truth_store.path)!r} was recorded on another rig than the volume "
                            f"{str(volume_store.path)!r} (their [{section}] settings differ); evaluate against the "
                            f"store the volume was reconstructed from")


def derived_from(store, ancestor_id: str, depth: int = 4) -> bool | None:
    """Whether ``store`` was made from the store with id ``ancestor_id``, following the ``inputs``
    its record names (by their recorded paths, up to ``depth`` generations): True, False, or None
    when an input on the way is no longer where it was (unknown)."""
    unknown = False
    for reference in store.record.get("inputs") or []:
        if reference.get("id") == ancestor_id:
            return True
        if depth <= 1:
            unknown = True
            continue
        try:
            parent = open_store(reference.get("path", ""))
        except NlosError:
            unknown = True
            continue
        if parent.id != reference.get("id"):
            unknown = True  # the path now holds another store
            continue
        found = derived_from(parent, ancestor_id, depth - 1)
        if found:
            return True
        unknown |= found is None
    return None if unknown else False


def evaluate(volume_path: str | Path, truth_path: str | Path, threshold: float | None = None,
             against: str | Path | None = None, relative: float | None = None) -> dict:
    """Metrics of a volume store against the ``truth/`` group of a capture or transient store
    (and, with ``against``, its depth agreement with another volume store on the same grid)."""
    check_detection(threshold, relative)
    volume_store = open_store(volume_path, "volume")
    truth_store = open_store(truth_path, ("capture", "transient"))
    if not truth_store.has("truth/depth_m"):
        raise NlosError(f"{str(truth_path)!r} holds no ground truth (simulated stores hold it; an imported one "
                        f"does when `import tal` was given --truth)")
    check_same_scene_geometry(volume_store, truth_store)
    grid = VoxelGrid.from_dict(volume_store.metadata["grid"])
    truth = truth_for(truth_store, grid)
    threshold, relative = volume_detection(volume_store, threshold, relative)
    metrics = compare(volume_store.array("volume"), grid, truth["depth_m"], truth["albedo"], truth["coverage"],
                      threshold, relative)
    if against is not None:
        reference = open_store(against, "volume")
        reference_grid = VoxelGrid.from_dict(reference.metadata["grid"])
        if not same_columns(reference_grid, grid):
            raise NlosError(f"{str(against)!r} has other columns than {str(volume_path)!r}; reconstruct both with "
                            f"the same --voxel-size to compare them (their depth sampling may differ)")
        check_same_scene_geometry(reference, truth_store)
        metrics |= agreement(volume_store.array("volume"), reference.array("volume"), grid, truth["depth_m"],
                             threshold, relative, reference_grid)
        metrics["against_is_from_the_truth"] = derived_from(reference, truth_store.id)
    metrics["scene"] = truth_store.settings.get("scene")
    metrics["truth_is_the_input"] = derived_from(volume_store, truth_store.id)
    metrics["seconds_solve"] = volume_store.metadata.get("seconds_solve")
    metrics["seconds_model"] = volume_store.metadata.get("seconds_model")
    return metrics
