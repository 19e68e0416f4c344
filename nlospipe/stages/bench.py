"""``nlospipe bench``: speed against error on the simulated rig, measured in one run.

A workload is a rig, a voxel size and a list of scenes. For every scene the simulator writes a
10-frame capture; then every configuration reconstructs it in a child process (so each gets its
own peak resident memory), and ``evaluate`` scores the result against the ground truth:

``full``      the default solver on ``||C P v - h||`` (ADMM, 3 IRL1 rounds, 30 iterations each)
``fast``      the ``--preset fast`` settings (patches two voxels wide, 1 round of 20 iterations)
``prefactored`` pre-factoring (``prefactor --method tikhonov``: i = C^-1 h with a GCV-chosen
              regularisation) then the default solver on ``||P v - i||``; its time includes prefactor
``fbp``       the baseline: filtered backprojection (Velten et al. 2012): ``A^T h`` (back-projection
              through C and P, i.e. a matched filter) followed by a Laplacian filter along depth,
              negative values clipped; scored with the same peak reading as our solver.

Besides the table, the run measures the sparse operator's achieved memory bandwidth against a
STREAM-like array copy on the same machine, and (``scaling=True``) the cost of building and
applying P for three sizes each of pixels (patch size), voxels and time bins.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import platform
import resource
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from nlospipe.errors import SettingsError
from nlospipe.progress import QUIET

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Workload:
    rig: str
    scenes: tuple[str, ...]
    voxel_size_m: float | None = None
    pixel_bin: int = 0
    frames: int = 10


WORKLOADS = {
    "small": Workload("calib/rigs/small.toml", ("letters", "empty")),
    "paper": Workload("calib/rigs/paper.toml", ("letters", "mirror", "albedo", "empty"), 0.05),
    "fine": Workload("calib/rigs/paper.toml", ("letters",), 0.025, pixel_bin=7),
}
CONFIGS = ("full", "prefactored", "fast", "fbp")


def preset(name: str, voxel_size_m: float | None, pixel_bin: int, rig):
    """(ReconstructSettings, ADMMSettings) of a named preset."""
    from nlospipe.solvers.admm import ADMMSettings
    from nlospipe.stages import model
    from nlospipe.stages.reconstruct import ReconstructSettings

    if name == "full":
        return ReconstructSettings(voxel_size_m, pixel_bin), ADMMSettings()
    if name == "fast":
        size = voxel_size_m or rig.settings.volume.voxel_size_m
        coarse = 2 * (pixel_bin or model.auto_bin(rig, size))
        return ReconstructSettings(voxel_size_m, coarse), ADMMSettings(irl1_rounds=1, max_iter=20)
    raise SettingsError(f"unknown preset {name!r}; choose full or fast")


def filtered_backprojection(data_op, data: np.ndarray) -> np.ndarray:
    """Velten et al. 2012 style FBP: back-project (``A^T b``), then a discrete Laplacian along depth
    (``-d^2/dz^2``, edges replicated), negative values set to zero."""
    back = data_op.adjoint(data).astype(np.float64)
    padded = np.concatenate([back[:1], back, back[-1:]], axis=0)
    filtered = 2 * back - padded[:-2] - padded[2:]
    return np.maximum(filtered, 0.0).astype(np.float32)


def _run_config(args) -> dict:
    """Child process: one configuration on one capture; returns timings, memory, operator size, metrics."""
    config, capture, calibration, out_dir, voxel, pixel_bin = args
    from nlospipe.stages.evaluate import compare, truth_for
    from nlospipe.stages.reconstruct import load_problem, rig_of
    from nlospipe.solvers.admm import solve_irl1
    from nlospipe.stores.store import open_store

    rig = rig_of(open_store(capture))
    settings, solver = preset("fast" if config == "fast" else "full", voxel, pixel_bin, rig)
    t0 = time.perf_counter()
    t_prefactor = 0.0
    source, cal = capture, calibration
    if config == "prefactored":
        from nlospipe.stages.prefactor import PrefactorSettings, prefactor

        source = str(Path(out_dir) / f"transient-{Path(capture).stem}.zarr")
        prefactor(capture, source, calibration, PrefactorSettings(method="tikhonov"), overwrite=True)
        t_prefactor = time.perf_counter() - t0
        cal = None
    problem = load_problem(source, cal, settings)
    t_model = time.perf_counter() - t0
    t1 = time.perf_counter()
    if config == "fbp":
        volume = filtered_backprojection(problem.data_op, problem.data)
        iterations = 0
    else:
        result = solve_irl1(problem.data_op, problem.data, solver, column_norms=problem.column_norms)
        volume, iterations = result.volume, len(result.history)
    t_solve = time.perf_counter() - t1
    truth = truth_for(open_store(capture), problem.grid)
    if config == "fbp":
        # FBP output has arbitrary units: read it with the threshold at the same fraction of its
        # maximum as the default threshold is of a full white voxel (0.1 of about 0.8)
        from nlospipe.stages.surface import DEFAULT_THRESHOLD

        threshold = DEFAULT_THRESHOLD / 0.8 * float(volume.max()) if volume.max() > 0 else 1.0
    else:
        from nlospipe.stages.surface import DEFAULT_THRESHOLD as threshold
    metrics = compare(volume, problem.grid, truth["depth_m"], truth["albedo"], truth["coverage"], threshold)
    op_info = problem.info["operator"]
    return {"config": config, "seconds_prefactor": t_prefactor, "seconds_model": t_model - t_prefactor,
            "seconds_solve": t_solve, "seconds_total": t_model + t_solve, "iterations": iterations,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "operator_nnz": op_info.get("nnz"), "operator_mb": (op_info.get("estimated_bytes") or 0) / 1e6,
            "patches": op_info["patches"], "voxels": op_info["voxels"], "metrics": metrics}


def _child(args):
    return _run_config(args)


def stream_copy_gb_s(megabytes: int = 256, repeats: int = 5) -> float:
    """Best-of-``repeats`` bandwidth of ``numpy.copyto`` on two arrays of ``megabytes`` MB (read + write)."""
    a = np.ones(megabytes * (1 << 20) // 8)
    b = np.empty_like(a)
    np.copyto(b, a)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t)
    return 2 * a.nbytes / best / 1e9


def spmv_bandwidth(op, repeats: int = 5) -> dict:
    """Achieved bandwidth of the sparse forward and adjoint: bytes that must move (values, indices,
    row pointers, input and output vectors once) over the best time of ``repeats`` applies."""
    m = op.matrix
    x = np.ones(op.isize, np.float32)
    y = np.ones(op.osize, np.float32)
    needed = m.data.nbytes + m.indices.nbytes + m.indptr.nbytes + x.nbytes + y.nbytes
    out = {"nnz": int(m.nnz), "bytes": int(needed)}
    for name, func, arg in (("forward", op.forward, x.reshape(op.ishape)), ("adjoint", op.adjoint, y.reshape(op.oshape))):
        func(arg)
        best = np.inf
        for _ in range(repeats):
            t = time.perf_counter()
            func(arg)
            best = min(best, time.perf_counter() - t)
        out[f"{name}_s"] = best
        out[f"{name}_gb_s"] = needed / best / 1e9
    return out


def _operator_for(rig_path: str, voxel, pixel_bin, time_bins=None):
    from nlospipe.rig.config import load_rig
    from nlospipe.rig.geometry import volume_grid
    from nlospipe.stages import model
    from nlospipe.transport.operator import build_sparse, SparseTransport

    rig = load_rig(ROOT / rig_path)
    grid = volume_grid(rig, voxel)
    pixel_index, points, normals = model.valid_pixels(rig)
    patches = model.wall_patches(rig, pixel_index, points, normals,
                                 pixel_bin or model.auto_bin(rig, grid.voxel_size[0]))
    time_ns = rig.settings.pmd.time_ns
    if time_bins is not None:
        time_ns = time_ns[:time_bins]
    geom = model.transport_geometry(rig, patches, grid, time_ns)
    t = time.perf_counter()
    matrix = build_sparse(geom)
    build_s = time.perf_counter() - t
    return SparseTransport(matrix, oshape=geom.oshape, ishape=geom.ishape), build_s, patches.count, grid


def scaling_table(rig_path: str = "calib/rigs/paper.toml") -> list[dict]:
    """Build time, size and apply time of P for three sizes each of pixels (patch side 2x, 1.4x, 1x
    the automatic one), voxels (voxel edge 2x, 1.5x, 1x the rig's) and time bins (1/3, 2/3, all)."""
    from nlospipe.rig.config import load_rig
    from nlospipe.stages import model

    rig = load_rig(ROOT / rig_path)
    voxel = rig.settings.volume.voxel_size_m
    auto = model.auto_bin(rig, voxel)
    bins = rig.settings.pmd.time_bins
    rows = []
    cases = ([("patches", {"voxel": voxel, "pixel_bin": max(1, round(f * auto))}) for f in (2.0, 1.4, 1.0)]
             + [("voxels", {"voxel": f * voxel, "pixel_bin": auto}) for f in (2.0, 1.5, 1.0)]
             + [("time bins", {"voxel": voxel, "pixel_bin": auto, "time_bins": t})
                for t in (bins // 3, 2 * bins // 3, bins)])
    for axis, kw in cases:
        op, build_s, patches, grid = _operator_for(rig_path, kw["voxel"], kw["pixel_bin"], kw.get("time_bins"))
        bw = spmv_bandwidth(op, repeats=3)
        rows.append({"axis": axis, "patches": patches, "voxels": grid.size, "time_bins": op.oshape[1],
                     "nnz": bw["nnz"], "matrix_mb": bw["bytes"] / 1e6, "build_s": build_s,
                     "forward_s": bw["forward_s"], "adjoint_s": bw["adjoint_s"]})
        del op
    return rows


@dataclass
class BenchResult:
    workload: str
    machine: str
    rows: list[dict] = field(default_factory=list)
    bandwidth: dict = field(default_factory=dict)
    scaling: list[dict] = field(default_factory=list)
    simulate_s: dict = field(default_factory=dict)


def machine_description() -> str:
    import os

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem_gb:.0f} GiB RAM, Python {platform.python_version()}"


def run_bench(workload: str, out_dir: str | Path, configs=CONFIGS, scenes=None, scaling: bool = False,
              progress=QUIET) -> BenchResult:
    """Run a workload (see the module docstring) and return all measurements."""
    from nlospipe.rig.config import load_rig
    from nlospipe.stages.simulate import SceneSettings, write_capture, write_true_calibration

    if workload not in WORKLOADS:
        raise SettingsError(f"unknown workload {workload!r}; choose one of {', '.join(WORKLOADS)}")
    spec = WORKLOADS[workload]
    scenes = tuple(scenes or spec.scenes)
    out = Path(out_dir) / workload
    out.mkdir(parents=True, exist_ok=True)
    rig = load_rig(ROOT / spec.rig)
    result = BenchResult(workload, machine_description())
    calibration = out / "calib-true.zarr"
    if not calibration.exists():
        write_true_calibration(rig, calibration)
    context = mp.get_context("fork")
    with progress.task(f"bench {workload}", total=len(scenes) * len(configs)) as advance:
        for scene in scenes:
            capture = out / f"capture-{scene}.zarr"
            t = time.perf_counter()
            if not capture.exists():
                write_capture(rig, SceneSettings(scene, spec.frames, 0), capture)
            result.simulate_s[scene] = time.perf_counter() - t
            for config in configs:
                with context.Pool(1) as pool:
                    row = pool.apply(_child, ((config, str(capture), str(calibration), str(out), spec.voxel_size_m,
                                               spec.pixel_bin),))
                row["scene"] = scene
                result.rows.append(row)
                advance(1, status=f"{scene} {config}: {row['seconds_total']:.1f} s, median depth error "
                                  f"{row['metrics'].get('depth_median_m', float('nan')):.3f} m")
    with progress.task("memory bandwidth", total=2) as advance:
        copy = stream_copy_gb_s()
        advance(1)
        op, _, _, _ = _operator_for(spec.rig, spec.voxel_size_m, spec.pixel_bin)
        spmv = spmv_bandwidth(op)
        del op
        advance(1)
    result.bandwidth = {"copy_gb_s": copy, **spmv, "forward_ratio": spmv["forward_gb_s"] / copy,
                        "adjoint_ratio": spmv["adjoint_gb_s"] / copy}
    if scaling:
        with progress.task("scaling", total=1) as advance:
            result.scaling = scaling_table(spec.rig)
            advance(1)
    return result


def save(result: BenchResult, json_path: Path, png_path: Path | None) -> None:
    """Write the result as JSON and (optionally) a PNG plot of median depth error against time."""
    def clean(value):
        if isinstance(value, float) and not np.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, list):
            return [clean(v) for v in value]
        return value

    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(clean(asdict(result)), indent=2))
    if png_path is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    markers = {"full": "o", "prefactored": "D", "fast": "s", "fbp": "^"}
    for row in result.rows:
        error = row["metrics"].get("depth_median_m")
        if error is None or not np.isfinite(error):
            continue
        ax.scatter(row["seconds_total"], error, marker=markers.get(row["config"], "x"))
        ax.annotate(f"{row['scene']} {row['config']}", (row["seconds_total"], error), fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("reconstruction time (s)")
    ax.set_ylabel("median depth error (m)")
    ax.set_title(f"nlospipe bench {result.workload}")
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)
