"""y-tal's NLOS capture format (HDF5), read and written with h5py: one laser spot, a sensor grid.

The layout (y-tal's ``NLOSCaptureData``; every length in metres, time as optical path length):

==================================  =====================  ============================================
dataset                             shape                  meaning
==================================  =====================  ============================================
``H``                               (T, Sx, Sy) or (T, S)  radiance per time bin and sensor point
``H_format``                        (1,) int (enum)        1 ``T_Sx_Sy`` (grid), 3 ``T_Si`` (flat list);
                                                           2 ``T_Lx_Ly_Sx_Sy``, 4 ``T_Li_Si`` carry a
                                                           laser index (not read here)
``sensor_grid_xyz`` / ``_normals``  (Sx, Sy, 3) or (S, 3)  wall points seen by the sensor, their normals
``sensor_grid_format``              (1,) int (enum)        2 ``X_Y_3`` (grid) or 1 ``N_3`` (list)
``sensor_xyz``                      (3,)                   sensor origin (the camera)
``laser_grid_xyz`` / ``_normals``   (1, 1, 3) or (L, 3)    laser spot(s) on the wall, their normals
``laser_grid_format``               (1,) int (enum)        as ``sensor_grid_format``
``laser_xyz``                       (3,)                   laser origin
``t_start``, ``delta_t``            scalars                start and width of the time bins, metres
``t_accounts_first_and_last_bounces``  bool                False: bin paths exclude laser -> spot and
                                                           wall point -> sensor
``scene_info``                      string (YAML) or group  free-form description (optional)
==================================  =====================  ============================================

Bin ``k`` of sensor point ``w`` is a box bin: with the flag False it holds the paths of total
length ``t_start + k delta_t + |l - l0| + |w - c|`` to the same plus ``delta_t`` (``l0`` laser
origin, ``l`` spot, ``c`` sensor origin); with the flag True the bins are already total path
length. :meth:`TalCapture.fixed_legs_m` is that per-point offset.

Sensor points are kept flat, x-major: point ``i = ix * Sy + iy`` of a ``(Sx, Sy)`` grid (the
C-order flattening of ``H[t, ix, iy]``). This module knows nothing of nlospipe's stores;
:mod:`nlospipe.stages.interchange` converts.
"""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlospipe.errors import NlosError, OutputExistsError

H_FORMATS = {0: "UNKNOWN", 1: "T_Sx_Sy", 2: "T_Lx_Ly_Sx_Sy", 3: "T_Si", 4: "T_Li_Si"}
"""y-tal's ``HFormat`` values (tal/enums.py, as stored by y-tal 0.20)."""
GRID_FORMATS = {0: "UNKNOWN", 1: "N_3", 2: "X_Y_3"}
"""y-tal's ``GridFormat`` values."""
READABLE_H_FORMATS = ("T_Sx_Sy", "T_Si")
LASER_INDEXED_H_FORMATS = ("T_Lx_Ly_Sx_Sy", "T_Li_Si", "T_Si_Li")
REQUIRED = ("H", "H_format", "sensor_grid_xyz", "sensor_grid_normals", "sensor_xyz", "laser_grid_xyz",
            "laser_grid_normals", "laser_xyz", "t_start", "delta_t", "t_accounts_first_and_last_bounces")
CONFOCAL_TOLERANCE_M = 1e-6


@dataclass(frozen=True, eq=False)
class TalCapture:
    """One non-confocal, single-spot capture.

    Attributes
    ----------
    H
        (T, S) radiance per time bin (arbitrary units), sensor points flat in x-major order.
    grid_shape
        ``(Sx, Sy)`` for a grid capture (``T_Sx_Sy``), None for a flat list (``T_Si``).
    sensor_points, sensor_normals
        (S, 3) wall points (m) and unit normals, in the order of ``H``'s columns.
    sensor_origin, laser_origin, laser_spot, laser_normal
        (3,) sensor origin ``c``, laser origin ``l0``, spot ``l`` (m), unit normal at the spot.
    t_start_m, delta_t_m
        Start of bin 0 and bin width, metres of optical path.
    accounts_first_last
        ``t_accounts_first_and_last_bounces``: the bins are total path length when True.
    scene_info
        The file's ``scene_info`` as text (None when absent or empty).
    """

    H: np.ndarray
    grid_shape: tuple[int, int] | None
    sensor_points: np.ndarray
    sensor_normals: np.ndarray
    sensor_origin: np.ndarray
    laser_origin: np.ndarray
    laser_spot: np.ndarray
    laser_normal: np.ndarray
    t_start_m: float
    delta_t_m: float
    accounts_first_last: bool = False
    scene_info: str | None = None

    def __post_init__(self):
        if self.H.ndim != 2:
            raise ValueError(f"H must be (T, S), got shape {self.H.shape}")
        bins, points = self.H.shape
        if self.sensor_points.shape != (points, 3) or self.sensor_normals.shape != (points, 3):
            raise ValueError(f"sensor_points and sensor_normals must be ({points}, 3)")
        if self.grid_shape is not None and int(np.prod(self.grid_shape)) != points:
            raise ValueError(f"grid_shape {self.grid_shape} does not hold {points} points")
        for name in ("sensor_origin", "laser_origin", "laser_spot", "laser_normal"):
            if np.shape(getattr(self, name)) != (3,):
                raise ValueError(f"{name} must be 3 numbers")
        if not (np.isfinite(self.delta_t_m) and self.delta_t_m > 0 and np.isfinite(self.t_start_m)):
            raise ValueError("delta_t_m must be > 0 and t_start_m finite")

    @property
    def bins(self) -> int:
        return int(self.H.shape[0])

    @property
    def points(self) -> int:
        return int(self.H.shape[1])

    def fixed_legs_m(self) -> np.ndarray:
        """(S,) what turns a bin's path length into the total path: ``|l - l0| + |w - c|`` per
        sensor point ``w`` when the bins exclude the first and last bounce, else zeros (metres)."""
        if self.accounts_first_last:
            return np.zeros(self.points)
        first = float(np.linalg.norm(self.laser_spot - self.laser_origin))
        return first + np.linalg.norm(self.sensor_points - self.sensor_origin, axis=1)


def _label(path: Path) -> str:
    return f"tal file {str(path)!r}"


def _dataset(f, name: str, label: str) -> np.ndarray:
    import h5py

    node = f[name]
    if not isinstance(node, h5py.Dataset):
        raise NlosError(f"{label}: {name!r} is a group, expected a dataset")
    if node.shape is None:
        raise NlosError(f"{label}: dataset {name!r} is empty")
    return np.asarray(node[()])


def _numeric(f, name: str, label: str, shape: tuple | None = None) -> np.ndarray:
    value = _dataset(f, name, label)
    if value.dtype.kind not in "iuf":
        raise NlosError(f"{label}: dataset {name!r} must hold real numbers, got dtype {value.dtype}")
    if shape is not None and value.shape != shape:
        want = " x ".join(map(str, shape)) or "a scalar"
        raise NlosError(f"{label}: dataset {name!r} has shape {value.shape}, expected {want}")
    finite = np.isfinite(value)
    if not finite.all():
        raise NlosError(f"{label}: dataset {name!r} holds {int((~finite).sum())} non-finite value(s) (NaN or inf)")
    return value


def _scalar(f, name: str, label: str) -> float:
    value = _numeric(f, name, label)
    if value.size != 1:
        raise NlosError(f"{label}: dataset {name!r} must be one number, got shape {value.shape}")
    return float(value.reshape(-1)[0])


def _enum_name(f, name: str, table: dict[int, str], label: str) -> tuple[int, str | None]:
    """The value of an enum dataset and its name: from the file's own enum type when it has one."""
    import h5py

    value = _dataset(f, name, label)
    if value.size != 1 or value.dtype.kind not in "iu":
        raise NlosError(f"{label}: dataset {name!r} must be one integer (a y-tal enum), got {value!r}")
    number = int(value.reshape(-1)[0])
    mapping = h5py.check_enum_dtype(f[name].dtype)
    if mapping:
        names = {int(v): k for k, v in mapping.items()}
        return number, names.get(number)
    return number, table.get(number)


def _unit(vectors: np.ndarray, name: str, label: str) -> np.ndarray:
    norms = np.linalg.norm(vectors, axis=-1, keepdims=True)
    if np.any(norms < 1e-9):
        raise NlosError(f"{label}: {name!r} holds a zero vector (normals must have unit length)")
    return vectors / norms


def _text(node) -> str | None:
    """``scene_info`` as text: a string dataset as is, a group as ``key: value`` lines."""
    import h5py

    if isinstance(node, h5py.Group):
        lines = []
        for key in node:
            value = _text(node[key])
            if value is None:
                continue
            if "\n" in value.strip():
                lines.append(f"{key}:")
                lines.extend(f"  {line}" for line in value.strip().splitlines())
            else:
                lines.append(f"{key}: {value.strip()}")
        return "\n".join(lines) + "\n" if lines else None
    if node.shape is None:
        return None
    value = node[()]
    if isinstance(value, np.ndarray):
        if value.size != 1:
            return np.array2string(value, threshold=20)
        value = value.reshape(-1)[0]
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return str(value.item() if isinstance(value, np.generic) else value)


def scene_name(scene_info: str | None) -> str | None:
    """The ``scene:`` entry of a ``scene_info`` text (top-level ``key: value`` lines), else None."""
    for line in (scene_info or "").splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == "scene" and not line[:1].isspace():
            value = value.strip().strip("'\"")
            return value or None
    return None


def exported_by_nlospipe(path: str | Path) -> bool:
    """Whether ``path`` is an HDF5 file that ``nlospipe export tal`` wrote (its ``scene_info`` has
    a top-level ``exported_by: "nlospipe ..."`` line): the only kind of file ``--overwrite`` replaces."""
    import h5py

    try:
        with h5py.File(str(path), "r") as f:
            text = _text(f["scene_info"]) if "scene_info" in f else None
    except (OSError, KeyError, ValueError):
        return False
    for line in (text or "").splitlines():
        key, sep, value = line.partition(":")
        if sep and key == "exported_by" and value.strip().strip("'\"").startswith("nlospipe"):
            return True
    return False


def read_tal(path: str | Path) -> TalCapture:
    """Read a single-spot, non-confocal y-tal capture; every refusal is an :class:`NlosError` naming the problem.

    Refused: a file that is not HDF5 or lacks a dataset of the format; ``H_format`` values with
    a laser index (``T_Lx_Ly_Sx_Sy``, ``T_Li_Si``) or unknown ones; several laser points;
    confocal captures (the sensor points are the laser points); shapes that do not match
    ``H``; NaN or inf anywhere; ``delta_t <= 0``.
    """
    import h5py

    path = Path(path)
    label = _label(path)
    if not path.exists():
        raise NlosError(f"{label} does not exist")
    if path.is_dir():
        raise NlosError(f"{label} is a folder, not an HDF5 file")
    if not h5py.is_hdf5(str(path)):
        raise NlosError(f"{label} is not an HDF5 file (y-tal captures are HDF5, e.g. written by tal.io)")
    try:
        with h5py.File(str(path), "r") as f:
            return _parse(f, label)
    except OSError as exc:
        raise NlosError(f"{label}: cannot read it as HDF5: {exc}") from exc


def _parse(f, label: str) -> TalCapture:
    missing = [name for name in REQUIRED if name not in f]
    if missing:
        raise NlosError(f"{label} is not a y-tal capture: dataset(s) {', '.join(missing)} missing")
    number, name = _enum_name(f, "H_format", H_FORMATS, label)
    if name in LASER_INDEXED_H_FORMATS:
        raise NlosError(f"{label}: H_format {number} ({name}) has a laser index (several laser points or a "
                        f"confocal scan); nlospipe models one laser spot (T_Sx_Sy or T_Si only)")
    if name not in READABLE_H_FORMATS:
        known = ", ".join(f"{k} {v}" for k, v in H_FORMATS.items() if k)
        shown = f"{number} ({name})" if name else str(number)
        raise NlosError(f"{label}: unknown or unsupported H_format {shown}; readable: 1 T_Sx_Sy and 3 T_Si "
                        f"(y-tal's values: {known})")
    H = _numeric(f, "H", label)
    grid = _numeric(f, "sensor_grid_xyz", label)
    if name == "T_Sx_Sy":
        if H.ndim != 3:
            raise NlosError(f"{label}: H_format T_Sx_Sy needs H of shape (T, Sx, Sy), got {H.shape}")
        bins, sx, sy = H.shape
        grid_shape: tuple[int, int] | None = (sx, sy)
        want = (sx, sy, 3)
    else:
        if H.ndim != 2:
            raise NlosError(f"{label}: H_format T_Si needs H of shape (T, S), got {H.shape}")
        bins, sx = H.shape
        grid_shape = None
        want = (sx, 3)
    if bins < 1 or H[0].size < 1:
        raise NlosError(f"{label}: H holds no time bin or no sensor point (shape {H.shape})")
    if grid.shape != want:
        raise NlosError(f"{label}: sensor_grid_xyz has shape {grid.shape}, but H of shape {H.shape} "
                        f"({name}) needs {want}")
    normals = _numeric(f, "sensor_grid_normals", label, want)
    points = grid.reshape(-1, 3).astype(np.float64)
    normals = _unit(normals.reshape(-1, 3).astype(np.float64), "sensor_grid_normals", label)
    laser_grid = _numeric(f, "laser_grid_xyz", label)
    laser_normals = _numeric(f, "laser_grid_normals", label, laser_grid.shape)
    if laser_grid.shape[-1:] != (3,):
        raise NlosError(f"{label}: laser_grid_xyz must end in an axis of 3 (x, y, z), got shape {laser_grid.shape}")
    spots = laser_grid.reshape(-1, 3).astype(np.float64)
    if len(spots) == len(points) and np.allclose(spots, points, rtol=0, atol=CONFOCAL_TOLERANCE_M):
        raise NlosError(f"{label} is a confocal capture (its laser points are its sensor points); nlospipe "
                        f"models one fixed laser spot seen from many wall points")
    if len(spots) != 1:
        raise NlosError(f"{label} has {len(spots)} laser points; nlospipe models one laser spot "
                        f"(split the capture per laser point)")
    H = H.reshape(bins, -1)
    if H.dtype.kind != "f":
        H = H.astype(np.float32)
    return TalCapture(
        H=H, grid_shape=grid_shape, sensor_points=points, sensor_normals=normals,
        sensor_origin=_position(f, "sensor_xyz", label), laser_origin=_position(f, "laser_xyz", label),
        laser_spot=spots[0],
        laser_normal=_unit(laser_normals.reshape(-1, 3)[0].astype(np.float64), "laser_grid_normals", label),
        t_start_m=_scalar(f, "t_start", label), delta_t_m=_checked_step(_scalar(f, "delta_t", label), label),
        accounts_first_last=_flag(f, label), scene_info=_text(f["scene_info"]) if "scene_info" in f else None)


def _position(f, name: str, label: str) -> np.ndarray:
    value = _numeric(f, name, label)
    if value.size != 3:
        raise NlosError(f"{label}: dataset {name!r} must hold 3 numbers (x, y, z), got shape {value.shape}")
    return value.reshape(3).astype(np.float64)


def _checked_step(delta_t: float, label: str) -> float:
    if delta_t <= 0:
        raise NlosError(f"{label}: delta_t must be > 0 (metres of optical path per bin), got {delta_t}")
    return delta_t


def _flag(f, label: str) -> bool:
    value = _dataset(f, "t_accounts_first_and_last_bounces", label)
    if value.size != 1 or value.dtype.kind not in "biu":
        raise NlosError(f"{label}: t_accounts_first_and_last_bounces must be one boolean, got {value!r}")
    return bool(value.reshape(-1)[0])


def _enum_dataset(f, name: str, table: dict[int, str], value: int) -> None:
    import h5py

    dtype = h5py.enum_dtype({v: k for k, v in table.items()}, basetype="i")
    f.create_dataset(name, data=np.array([value], dtype=np.int32), dtype=dtype)


def write_tal(path: str | Path, capture: TalCapture, overwrite: bool = False) -> Path:
    """Write ``capture`` in y-tal's layout: ``T_Sx_Sy`` with an ``X_Y_3`` sensor grid when it has
    ``grid_shape``, else ``T_Si`` with an ``N_3`` list; one laser point.

    The file is written to ``<path>.tmp-<hex>`` beside it and renamed onto ``path`` once
    complete; an existing ``path`` is replaced only with ``overwrite``.
    """
    import h5py

    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"output {str(path)!r} already exists; pass --overwrite to replace it")
    if path.is_dir():
        raise NlosError(f"output {str(path)!r} is a folder; refusing to replace it with a file")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{uuid.uuid4().hex[:12]}")
    code = {v: k for k, v in H_FORMATS.items()}
    grid_code = {v: k for k, v in GRID_FORMATS.items()}
    try:
        with h5py.File(str(tmp), "w") as f:
            if capture.grid_shape is not None:
                sx, sy = capture.grid_shape
                f.create_dataset("H", data=capture.H.reshape(capture.bins, sx, sy).astype(np.float32))
                _enum_dataset(f, "H_format", H_FORMATS, code["T_Sx_Sy"])
                grid = (sx, sy, 3)
                _enum_dataset(f, "sensor_grid_format", GRID_FORMATS, grid_code["X_Y_3"])
                laser = (1, 1, 3)
                _enum_dataset(f, "laser_grid_format", GRID_FORMATS, grid_code["X_Y_3"])
            else:
                f.create_dataset("H", data=capture.H.astype(np.float32))
                _enum_dataset(f, "H_format", H_FORMATS, code["T_Si"])
                grid = (capture.points, 3)
                _enum_dataset(f, "sensor_grid_format", GRID_FORMATS, grid_code["N_3"])
                laser = (1, 3)
                _enum_dataset(f, "laser_grid_format", GRID_FORMATS, grid_code["N_3"])
            f.create_dataset("sensor_grid_xyz", data=capture.sensor_points.reshape(grid).astype(np.float64))
            f.create_dataset("sensor_grid_normals", data=capture.sensor_normals.reshape(grid).astype(np.float64))
            f.create_dataset("sensor_xyz", data=np.asarray(capture.sensor_origin, np.float64))
            f.create_dataset("laser_grid_xyz", data=np.asarray(capture.laser_spot, np.float64).reshape(laser))
            f.create_dataset("laser_grid_normals", data=np.asarray(capture.laser_normal, np.float64).reshape(laser))
            f.create_dataset("laser_xyz", data=np.asarray(capture.laser_origin, np.float64))
            f.create_dataset("t_start", data=np.float64(capture.t_start_m))
            f.create_dataset("delta_t", data=np.float64(capture.delta_t_m))
            f.create_dataset("t_accounts_first_and_last_bounces", data=np.bool_(capture.accounts_first_last))
            if capture.scene_info is None:
                f.create_dataset("scene_info", data=h5py.Empty("f"))
            else:
                f.create_dataset("scene_info", data=capture.scene_info, dtype=h5py.string_dtype("utf-8"))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
