"""``nlospipe bench``: speed against error on the simulated rig, measured in one run.

A workload is a rig, a voxel size and a list of scenes. For every scene the simulator writes a
10-frame capture; then every configuration reconstructs it in a child process (so each gets its
own peak resident memory), and ``evaluate`` scores the result against the ground truth:

``full``      the default solver on ``||C P v - h||`` (ADMM, 3 IRL1 rounds, 30 iterations each) over the
              whole grid (``--coarse-to-fine 1``)
``fast``      the ``--preset fast`` settings (patches two voxels wide, 1 round of 20 iterations, whole grid)
``precond``   ``full`` with ``--precondition`` (the solve in the column-normalised variable)
``c2f``       coarse-to-fine (``--coarse-to-fine 2``): the default solver at twice the voxel edge, then
              the default solver on the fine voxels near the coarse surface; its time includes both
``prefactored`` pre-factoring (``prefactor --method tikhonov``: i = C^-1 h with a GCV-chosen
              regularisation) then the default solver on the transient (``--time-model auto``: the
              weighted ``||L (A P v - i)||``, docs/reconstruct.md); its time includes prefactor
``fbp``       the baseline: filtered backprojection (Velten et al. 2012): ``A^T h`` (back-projection
              through C and P, i.e. a matched filter) followed by a Laplacian filter along depth,
              negative values clipped; scored with the same peak reading as our solver.

Besides the table, the run measures the sparse operator's achieved memory bandwidth (our threaded
kernel, and scipy's single-threaded product as the baseline) against a STREAM-like array copy on
the same machine, single-threaded and threaded (:func:`measure_bandwidth` runs only that part),
and (``scaling=True``) the cost of building and applying P for three sizes each of pixels (patch
size), voxels and time bins.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nlospipe.errors import SettingsError, default_sigterm
from nlospipe.machine import machine_description
from nlospipe.progress import QUIET
from nlospipe.reconstruction.backprojection import filtered_backprojection

ROOT = Path(__file__).resolve().parents[2]


# MiB per copy array: twice the 480 MiB last-level cache of the machine in docs/benchmarks.md
# (with 256 MiB arrays the threaded copy read 26 GB/s in some processes and 47 in others)
COPY_MEGABYTES = 1024


@dataclass(frozen=True)
class Workload:
    rig: str
    scenes: tuple[str, ...]
    voxel_size_m: float | None = None
    pixel_bin: int = 0
    frames: int = 10
    copy_megabytes: int = COPY_MEGABYTES  # per array of the STREAM-like copies


WORKLOADS = {
    # small is the smoke test (seconds): its 1 MB P lives in cache, so its ratios say little anyway
    "small": Workload("calib/rigs/small.toml", ("letters", "empty"), copy_megabytes=256),
    "paper": Workload("calib/rigs/paper.toml", ("letters", "mirror", "albedo", "empty"), 0.05),
    "fine": Workload("calib/rigs/paper.toml", ("letters",), 0.025, pixel_bin=7),
}
CONFIGS = ("full", "prefactored", "fast", "fbp", "c2f", "precond")


def preset(name: str, voxel_size_m: float | None, pixel_bin: int, rig):
    """(ReconstructSettings, ADMMSettings) of a named preset."""
    from nlospipe.forward.wall_patches import auto_bin
    from nlospipe.reconstruction.problem import ReconstructSettings
    from nlospipe.solvers.admm import ADMMSettings

    if name == "full":
        return ReconstructSettings(voxel_size_m, pixel_bin, coarse_factor=1), ADMMSettings()
    if name == "precond":
        return ReconstructSettings(voxel_size_m, pixel_bin, coarse_factor=1), ADMMSettings(precondition=True)
    if name == "c2f":
        return ReconstructSettings(voxel_size_m, pixel_bin, coarse_factor=2), ADMMSettings()
    if name == "fast":
        size = voxel_size_m or rig.settings.volume.voxel_size_m
        coarse = 2 * (pixel_bin or auto_bin(rig, size))
        return ReconstructSettings(voxel_size_m, coarse, coarse_factor=1), ADMMSettings(irl1_rounds=1, max_iter=20)
    raise SettingsError(f"unknown preset {name!r}; choose full, c2f, precond or fast")


def _run_config(args) -> dict:
    """Child process: one configuration on one capture; returns timings, memory, operator size, metrics."""
    config, capture, calibration, out_dir, voxel, pixel_bin = args
    from nlospipe.reconstruction.metrics import compare
    from nlospipe.reconstruction.problem import coarse_to_fine, load_problem, rig_of
    from nlospipe.scenes.stored_truth import truth_for
    from nlospipe.solvers.admm import solve_irl1
    from nlospipe.stores.store import open_store

    rig = rig_of(open_store(capture))
    settings, solver = preset(config if config in ("fast", "c2f", "precond") else "full", voxel, pixel_bin, rig)
    t0 = time.perf_counter()
    t_prefactor = 0.0
    source, cal = capture, calibration
    if config == "prefactored":
        from nlospipe.stages.prefactor import PrefactorSettings, prefactor

        source = str(Path(out_dir) / f"transient-{Path(capture).stem}.zarr")
        prefactor(capture, source, calibration, PrefactorSettings(method="tikhonov"), overwrite=True)
        t_prefactor = time.perf_counter() - t0
        cal = None
    coarse = coarse_to_fine(source, cal, settings, solver)
    problem = load_problem(source, cal, settings, active=None if coarse is None else coarse.refinement.active)
    t_model = time.perf_counter() - t0
    t1 = time.perf_counter()
    if config == "fbp":
        volume = filtered_backprojection(problem.data_op, problem.data)
        iterations = 0
    else:
        result = solve_irl1(problem.data_op, problem.data, solver, column_norms=problem.column_norms,
                            column_norm_max=None if coarse is None else coarse.column_norm_max)
        volume, iterations = result.volume, len(result.history)
        if coarse is not None:
            volume = coarse.refinement.combine(volume)
    t_solve = time.perf_counter() - t1
    truth = truth_for(open_store(capture), problem.grid)
    # every configuration is read with the default detection of the rig's calibrated units, as a user
    # would (FBP's output has arbitrary units: it is read with the relative detection)
    from nlospipe.reconstruction.surface import default_detection

    detection = default_detection(config != "fbp")
    metrics = compare(volume, problem.grid, truth["depth_m"], truth["albedo"], truth["coverage"], *detection)
    op_info = problem.info["operator"]
    t_coarse = 0.0 if coarse is None else coarse.record["seconds"]
    return {"config": config, "seconds_prefactor": t_prefactor, "seconds_coarse": t_coarse,
            "seconds_model": t_model - t_prefactor - t_coarse,
            "coarse_to_fine": None if coarse is None else coarse.record,
            "seconds_solve": t_solve, "seconds_total": t_model + t_solve, "iterations": iterations,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "operator_nnz": op_info.get("nnz"), "operator_mb": (op_info.get("estimated_bytes") or 0) / 1e6,
            "patches": op_info["patches"], "voxels": op_info["voxels"], "metrics": metrics}


def _child(args):
    return _run_config(args)


def _best_seconds(funcs: dict, repeats: int) -> dict:
    """Best wall time of each ``funcs[name]()`` over ``repeats`` rounds (after one warm-up call
    each); the functions take turns within a round, so drifts of the machine hit all alike."""
    for func in funcs.values():
        func()
    best = dict.fromkeys(funcs, np.inf)
    for _ in range(repeats):
        for name, func in funcs.items():
            t = time.perf_counter()
            func()
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def _copy_arrays(megabytes: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.ones(megabytes * (1 << 20) // 8)
    return a, np.empty_like(a)


def _copy_gb_s(a: np.ndarray, b: np.ndarray, repeats: int, threaded: bool) -> float:
    if threaded:
        from nlospipe.forward.kernels import parallel_copy

        best = _best_seconds({"copy": lambda: parallel_copy(a, b)}, repeats)["copy"]
    else:
        best = _best_seconds({"copy": lambda: np.copyto(b, a)}, repeats)["copy"]
    return 2 * a.nbytes / best / 1e9


def spmv_bandwidth(op, repeats: int = 5, baseline: bool = True) -> dict:
    """Achieved bandwidth of the sparse forward and adjoint: bytes that must move (values, indices,
    row pointers, input and output vectors once) over the best time of ``repeats`` applies.

    ``op`` is a :class:`~nlospipe.forward.operator.SparseTransport` (numba kernel, all threads);
    with ``baseline`` its matrices are also multiplied by scipy's single-threaded CSR product
    (``scipy_*`` keys; ``*_speedup`` = scipy time / our time), the two taking turns.
    """
    import numba

    m, m_t = op.matrix, op.matrix_t  # the CSR of P^T that SparseTransport forms for the adjoint
    x = np.ones(op.isize, np.float32)
    y = np.ones(op.osize, np.float32)
    needed = m.data.nbytes + m.indices.nbytes + m.indptr.nbytes + x.nbytes + y.nbytes
    out = {"nnz": int(m.nnz), "bytes": int(needed), "threads": numba.get_num_threads()}
    funcs = {"forward": lambda: op.forward(x.reshape(op.ishape)), "adjoint": lambda: op.adjoint(y.reshape(op.oshape))}
    if baseline:
        funcs.update({"scipy_forward": lambda: m @ x, "scipy_adjoint": lambda: m_t @ y})
    best = _best_seconds(funcs, repeats)
    try:
        out["threading_layer"] = numba.threading_layer()
    except ValueError:  # no threaded launch yet: the matrix is small enough for the serial kernel
        out["threading_layer"] = None
    for name, seconds in best.items():
        out[f"{name}_s"] = seconds
        out[f"{name}_gb_s"] = needed / seconds / 1e9
    if baseline:
        for name in ("forward", "adjoint"):
            out[f"{name}_speedup"] = best[f"scipy_{name}"] / best[name]
    return out


def bandwidth_summary(copy_numpy_gb_s: float, copy_threaded_gb_s: float, spmv: dict,
                      copy_megabytes: int = COPY_MEGABYTES) -> dict:
    """The ``bandwidth`` record of a bench run: the reference ``copy_gb_s`` is the higher of the
    single-threaded and the threaded copy; ``*_ratio`` keys are achieved GB/s over it."""
    copy = max(copy_numpy_gb_s, copy_threaded_gb_s)
    out = {"copy_gb_s": copy, "copy_numpy_gb_s": copy_numpy_gb_s, "copy_threaded_gb_s": copy_threaded_gb_s,
           "copy_megabytes": copy_megabytes, **spmv}
    for name in ("forward", "adjoint", "scipy_forward", "scipy_adjoint"):
        if f"{name}_gb_s" in spmv:
            out[f"{name}_ratio"] = spmv[f"{name}_gb_s"] / copy
    return out


def measure_bandwidth(workload: str = "paper", repeats: int = 5, progress=QUIET) -> dict:
    """Only the memory-bandwidth part of :func:`run_bench` for a workload's operator: both copies,
    then P built and applied by our kernel and by scipy (see :func:`bandwidth_summary`)."""
    if workload not in WORKLOADS:
        raise SettingsError(f"unknown workload {workload!r}; choose one of {', '.join(WORKLOADS)}")
    spec = WORKLOADS[workload]
    with progress.task("memory bandwidth", total=3) as advance:
        a, b = _copy_arrays(spec.copy_megabytes)  # one pair for both copies: half the page faults
        copy_numpy = _copy_gb_s(a, b, repeats, threaded=False)
        advance(1)
        copy_threaded = _copy_gb_s(a, b, repeats, threaded=True)
        del a, b
        advance(1)
        op, _, _, _ = _operator_for(spec.rig, spec.voxel_size_m, spec.pixel_bin)
        spmv = spmv_bandwidth(op, repeats)
        del op
        advance(1)
    return bandwidth_summary(copy_numpy, copy_threaded, spmv, spec.copy_megabytes)


def bandwidth_lines(bw: dict) -> list[str]:
    """Human-readable lines of a ``bandwidth`` record (GB/s, ms, ratios to the copy reference)."""
    lines = [f"memory bandwidth: copy {bw['copy_gb_s']:.1f} GB/s (numpy, 1 thread "
             f"{bw.get('copy_numpy_gb_s', bw['copy_gb_s']):.1f}; threaded "
             f"{bw.get('copy_threaded_gb_s', float('nan')):.1f}, {bw.get('threads', '?')} threads)"]
    for name in ("forward", "adjoint"):
        line = (f"  P {name:7s} ours {bw[f'{name}_s'] * 1e3:6.1f} ms {bw[f'{name}_gb_s']:5.1f} GB/s "
                f"({bw[f'{name}_ratio']:.0%} of copy)")
        if f"scipy_{name}_s" in bw:
            line += (f"; scipy {bw[f'scipy_{name}_s'] * 1e3:6.1f} ms {bw[f'scipy_{name}_gb_s']:5.1f} GB/s "
                     f"({bw[f'scipy_{name}_ratio']:.0%}); speed-up {bw[f'{name}_speedup']:.2f}")
        lines.append(line)
    return lines


def _operator_for(rig_path: str, voxel, pixel_bin, time_bins=None):
    from nlospipe.forward.assembly import transport_geometry
    from nlospipe.forward.operator import SparseTransport, build_sparse
    from nlospipe.forward.wall_patches import auto_bin, valid_pixels, wall_patches
    from nlospipe.rig.config import load_rig
    from nlospipe.rig.geometry import volume_grid

    rig = load_rig(ROOT / rig_path)
    grid = volume_grid(rig, voxel)
    pixel_index, points, normals = valid_pixels(rig)
    patches = wall_patches(rig, pixel_index, points, normals,
                                 pixel_bin or auto_bin(rig, grid.voxel_size[0]))
    time_ns = rig.settings.pmd.time_ns
    if time_bins is not None:
        time_ns = time_ns[:time_bins]
    geom = transport_geometry(rig, patches, grid, time_ns)
    t = time.perf_counter()
    matrix = build_sparse(geom)
    build_s = time.perf_counter() - t
    return SparseTransport(matrix, oshape=geom.oshape, ishape=geom.ishape), build_s, patches.count, grid


def scaling_table(rig_path: str = "calib/rigs/paper.toml") -> list[dict]:
    """Build time, size and apply time of P for three sizes each of pixels (patch side 2x, 1.4x, 1x
    the automatic one), voxels (voxel edge 2x, 1.5x, 1x the rig's) and time bins (1/3, 2/3, all)."""
    from nlospipe.forward.wall_patches import auto_bin
    from nlospipe.rig.config import load_rig

    rig = load_rig(ROOT / rig_path)
    voxel = rig.settings.volume.voxel_size_m
    auto = auto_bin(rig, voxel)
    bins = rig.settings.pmd.time_bins
    rows = []
    cases = ([("patches", {"voxel": voxel, "pixel_bin": max(1, round(f * auto))}) for f in (2.0, 1.4, 1.0)]
             + [("voxels", {"voxel": f * voxel, "pixel_bin": auto}) for f in (2.0, 1.5, 1.0)]
             + [("time bins", {"voxel": voxel, "pixel_bin": auto, "time_bins": t})
                for t in (bins // 3, 2 * bins // 3, bins)])
    for axis, kw in cases:
        op, build_s, patches, grid = _operator_for(rig_path, kw["voxel"], kw["pixel_bin"], kw.get("time_bins"))
        bw = spmv_bandwidth(op, repeats=3, baseline=False)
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
                with context.Pool(1, initializer=default_sigterm) as pool:
                    row = pool.apply(_child, ((config, str(capture), str(calibration), str(out), spec.voxel_size_m,
                                               spec.pixel_bin),))
                row["scene"] = scene
                result.rows.append(row)
                advance(1, status=f"{scene} {config}: {row['seconds_total']:.1f} s, median depth error "
                                  f"{row['metrics'].get('depth_median_m', float('nan')):.3f} m")
    result.bandwidth = measure_bandwidth(workload, progress=progress)
    if scaling:
        with progress.task("scaling", total=1) as advance:
            result.scaling = scaling_table(spec.rig)
            advance(1)
    return result


def _clean(value):
    """JSON-able copy: non-finite floats become None."""
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


def save_json(result, json_path: Path) -> None:
    """Write a result dataclass as JSON (non-finite numbers as null)."""
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(_clean(asdict(result)), indent=2))


def save(result: BenchResult, json_path: Path, png_path: Path | None) -> None:
    """Write the result as JSON and (optionally) a PNG plot of median depth error against time."""
    save_json(result, json_path)
    if png_path is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    markers = {"full": "o", "prefactored": "D", "fast": "s", "fbp": "^", "c2f": "P"}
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
