"""``nlospipe batch MANIFEST.toml``: the stages over many captures, each capture a chain of Dask tasks.

A manifest (TOML; paths relative to its folder) names the captures, the stages and their settings::

    output_dir = "run/batch"                  # default: the manifest's folder / "batch"
    stages = ["prefactor", "reconstruct", "render", "evaluate"]   # any of these, in this order; default:
                                              # prefactor, reconstruct, render (evaluate needs truth)
    calibration = "run/calib.zarr"            # for captures (prefactor, or reconstruct of C P)
    cache_dir = "run/batch/operators"         # default: <output_dir>/operators, shared by every task

    [settings.prefactor]                      # flags of each stage without the leading "--"
    method = "tikhonov"
    [settings.reconstruct]
    max_iter = 30

    [[captures]]
    input = "run/capture-a.zarr"              # a capture (or a transient store: prefactor is skipped)
    name = "a"                                # default: the input's stem
    calibration = "run/other-calib.zarr"      # overrides the default
    truth = "run/capture-a.zarr"              # evaluate's --truth (default: the input)

Each stage of each capture is one Dask task running the command line (``python -m nlospipe``) in
a worker, so every check and message of the CLI holds; a capture's stages depend on each other,
captures run in parallel. Outputs go to ``<output_dir>/<name>/`` (``transient.zarr``,
``volume.zarr``, ``figures/``, ``metrics.json``). Every stage writes a stamp
``.batch-<stage>.json`` beside its output (its arguments and the ids of the stores it read); a
rerun skips a stage whose stamp matches and whose output is complete, so a changed setting or a
re-created input reruns that stage and the ones after it. A failed stage stops only its own
capture. The operator cache is one folder for all tasks, and a lock per operator
(:func:`nlospipe.reconstruction.operator_cache.building`) makes the tasks of one geometry build it once.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

from nlospipe.errors import PARENT_PID_VARIABLE, SettingsError

STAGES = ("prefactor", "reconstruct", "render", "evaluate")
"""The stages a manifest may name, in the order they run."""

MANIFEST_KEYS = {"output_dir", "stages", "calibration", "cache_dir", "settings", "captures"}
CAPTURE_KEYS = {"input", "name", "calibration", "truth"}

OWNED_SETTINGS = {"output", "o", "overwrite", "cache_dir", "calibration", "truth", "json", "help"}
"""Options batch sets itself (where each output goes, what it reads): a manifest setting of one of
these would send a stage's output elsewhere, onto an existing store that ``--overwrite`` replaces."""

PATH_SETTINGS = {"evaluate": {"against"}}
"""Settings that name a file or store: read relative to the manifest's folder, like its other paths."""


@dataclass
class Step:
    """One stage of one capture: the command line arguments, its output and the stores it reads."""

    stage: str
    args: list[str]
    output: Path
    reads: list[Path]
    stdout_to: Path | None = None   # evaluate: the JSON it prints


@dataclass
class CaptureTask:
    name: str
    steps: list[Step] = field(default_factory=list)


def _flags(settings: dict, stage: str, base: Path | None = None) -> list[str]:
    """``{max_iter: 30, heightfield: false}`` -> ``--max-iter 30 --no-heightfield`` (path settings
    resolved against ``base``, the manifest's folder)."""
    out = []
    for key, value in (settings or {}).items():
        if base is not None and str(key).replace("-", "_") in PATH_SETTINGS.get(stage, ()) and isinstance(value, str):
            value = str((base / Path(value).expanduser()).resolve())
        flag = "--" + str(key).replace("_", "-")
        if isinstance(value, bool):
            out.append(flag if value else "--no-" + flag[2:])
        elif isinstance(value, (int, float, str)):
            out.extend([flag, str(value)])
        else:
            raise SettingsError(f"manifest [settings.{stage}] {key}: give a number, a string or true/false")
    return out


def load_manifest(path: str | Path) -> tuple[list[CaptureTask], dict]:
    """The tasks of a manifest (module docstring); refuses unknown keys, stages and missing inputs."""
    path = Path(path)
    try:
        manifest = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SettingsError(f"manifest {str(path)!r}: {exc}") from exc
    unknown = set(manifest) - MANIFEST_KEYS
    if unknown:
        raise SettingsError(f"manifest {str(path)!r}: unknown key(s) {sorted(unknown)}; known: {sorted(MANIFEST_KEYS)}")
    base = path.parent
    for key in ("output_dir", "cache_dir", "calibration"):
        _need(manifest, key, str, "a path (a string)")
    resolve = lambda p: (base / Path(p).expanduser()).resolve() if p is not None else None  # noqa: E731
    stages = _need(manifest, "stages", list, "a list of stage names", ["prefactor", "reconstruct", "render"])
    bad = [s for s in stages if s not in STAGES]
    if bad or not stages:
        raise SettingsError(f"manifest stages {bad or stages}: choose from {', '.join(STAGES)}")
    if len(set(stages)) != len(stages):
        raise SettingsError(f"manifest stages {stages}: a stage is listed twice")
    stages = [s for s in STAGES if s in stages]
    settings = _need(manifest, "settings", dict, "a table of [settings.STAGE] tables", {})
    if set(settings) - set(STAGES):
        raise SettingsError(f"manifest [settings]: unknown stage(s) {sorted(set(settings) - set(STAGES))}")
    for stage, table in settings.items():
        if not isinstance(table, dict):
            raise SettingsError(f"manifest [settings] {stage}: give a table, [settings.{stage}], of its options")
        if stage not in stages:
            raise SettingsError(f"manifest [settings.{stage}]: the stage is not in stages {stages}, so its settings "
                                f"would be ignored; list it or remove the table")
        for key in table:
            if str(key).replace("-", "_") in OWNED_SETTINGS:
                raise SettingsError(f"manifest [settings.{stage}] {key}: batch sets this itself (outputs go to "
                                    f"output_dir/<name>/, inputs come from [[captures]] and the manifest's top keys)")
    out_dir = resolve(manifest.get("output_dir", "batch"))
    cache_dir = resolve(manifest.get("cache_dir")) or out_dir / "operators"
    captures = _need(manifest, "captures", list, "a list of [[captures]] tables", [])
    if not captures:
        raise SettingsError(f"manifest {str(path)!r} names no [[captures]]")
    tasks, names = [], set()
    for i, entry in enumerate(captures):
        if not isinstance(entry, dict):
            raise SettingsError(f"manifest capture {i + 1}: give a [[captures]] table with 'input'")
        extra = sorted(set(entry) - CAPTURE_KEYS)
        if extra or "input" not in entry:
            what = f"unknown key(s) {extra}" if extra else "no 'input'"
            raise SettingsError(f"manifest capture {i + 1}: {what}; a capture has 'input' and may have "
                                f"{sorted(CAPTURE_KEYS - {'input'})}")
        for key in CAPTURE_KEYS:
            _need(entry, key, str, "a string", label=f"capture {i + 1}")
        source = resolve(entry["input"])
        if not source.exists():
            raise SettingsError(f"manifest capture {i + 1}: input {str(source)!r} does not exist")
        name = entry.get("name") or source.stem
        if name == "operators" and manifest.get("cache_dir") is None:
            raise SettingsError(f"manifest capture {i + 1}: name 'operators' is the default operator cache's folder "
                                f"(output_dir/operators); give the capture another name, or set cache_dir")
        if name in (".", "..") or "/" in name or "\\" in name:
            raise SettingsError(f"manifest capture {i + 1}: name {name!r} must be a plain folder name (no '/' or "
                                f"'..'): its outputs go to output_dir/<name>/")
        if name in names:
            raise SettingsError(f"manifest: two captures are named {name!r}; give each a distinct 'name'")
        names.add(name)
        calibration = resolve(entry.get("calibration") or manifest.get("calibration"))
        truth = resolve(entry.get("truth")) or source
        tasks.append(_plan(name, source, calibration, truth, stages, settings, out_dir / name, cache_dir, base))
    return tasks, {"output_dir": str(out_dir), "cache_dir": str(cache_dir), "stages": stages}


def _need(table: dict, key: str, kind: type, what: str, default=None, label: str = "manifest"):
    """``table[key]`` (``default`` when absent), refused unless it is a ``kind``."""
    value = table.get(key, default)
    if value is not None and not isinstance(value, kind):
        raise SettingsError(f"{label if label == 'manifest' else 'manifest ' + label}: {key} = {value!r} must be "
                            f"{what}")
    return value


def _kind(path: Path) -> str:
    from nlospipe.stores.store import open_store

    return open_store(path, ("capture", "transient")).kind


def _plan(name, source, calibration, truth, stages, settings, folder: Path, cache_dir: Path,
          base: Path | None = None) -> CaptureTask:
    task = CaptureTask(name)
    kind = _kind(source)
    current = source
    if "prefactor" in stages and kind == "capture":
        if calibration is None:
            raise SettingsError(f"capture {name!r}: prefactor needs a calibration (manifest 'calibration')")
        out = folder / "transient.zarr"
        task.steps.append(Step("prefactor", ["prefactor", str(current), "--calibration", str(calibration),
                                             "-o", str(out), "--overwrite",
                                             *_flags(settings.get("prefactor"), "prefactor", base)],
                               out, [current, calibration]))
        current, kind = out, "transient"
    volume = folder / "volume.zarr"
    if "reconstruct" in stages:
        extra = ["--calibration", str(calibration)] if kind == "capture" else []
        if kind == "capture" and calibration is None:
            raise SettingsError(f"capture {name!r}: reconstruct of a capture needs a calibration")
        reads = [current] + ([calibration] if kind == "capture" else [])
        task.steps.append(Step("reconstruct", ["reconstruct", str(current), *extra, "-o", str(volume), "--overwrite",
                                               "--cache-dir", str(cache_dir),
                                               *_flags(settings.get("reconstruct"), "reconstruct", base)],
                               volume, reads))
    if "reconstruct" not in stages and ("render" in stages or "evaluate" in stages) and not volume.exists():
        raise SettingsError(f"capture {name!r}: {' and '.join(s for s in ('render', 'evaluate') if s in stages)} "
                            f"read(s) {str(volume)!r}, which does not exist and which no listed stage writes; "
                            f"add reconstruct to stages")
    if "render" in stages:
        figures = folder / "figures"
        task.steps.append(Step("render", ["render", str(volume), "-o", str(figures), "--overwrite",
                                          *_flags(settings.get("render"), "render", base)], figures, [volume]))
    if "evaluate" in stages:
        metrics = folder / "metrics.json"
        task.steps.append(Step("evaluate", ["evaluate", str(volume), "--truth", str(truth), "--json",
                                            *_flags(settings.get("evaluate"), "evaluate", base)],
                               metrics, [volume, truth], stdout_to=metrics))
    return task


def _input_ids(paths: list[Path]) -> list[str | None]:
    from nlospipe.stores.store import StoreError, open_store

    ids = []
    for p in paths:
        try:
            ids.append(open_store(p).id)
        except StoreError:
            ids.append(None)
    return ids


def _stamp(step: Step) -> Path:
    return step.output.parent / f".batch-{step.stage}.json"


def _finished(step: Step) -> bool:
    """Whether ``step`` ran before with the same arguments on the same input stores."""
    stamp = _stamp(step)
    if not stamp.exists() or not step.output.exists():
        return False
    try:
        recorded = json.loads(stamp.read_text())
    except (OSError, ValueError):
        return False
    if recorded.get("args") != step.args or recorded.get("input_ids") != _input_ids(step.reads):
        return False
    if step.output.suffix == ".zarr":
        from nlospipe.stores.store import StoreError, open_store

        try:
            return bool(open_store(step.output).record.get("complete"))
        except StoreError:
            return False
    if step.stage == "render":  # a figures folder is complete when every figure is there
        from nlospipe.stages.render import FILES

        return all((step.output / name).exists() for name in FILES)
    return True


def run_step(step: Step, upstream=None) -> dict:
    """Run one stage (a Dask task; ``upstream`` is the previous stage's result, which must have
    succeeded). Returns a plain dict: stage, status (done, skipped, failed, not run), seconds, message."""
    try:
        return _run_step(step, upstream)
    except Exception as exc:  # a task never raises: the others go on, the summary says why
        return {"stage": step.stage, "status": "failed", "seconds": 0.0, "message": f"{type(exc).__name__}: {exc}"}


def _run_step(step: Step, upstream) -> dict:
    if upstream is not None and upstream["status"] not in ("done", "skipped"):
        return {"stage": step.stage, "status": "not run", "seconds": 0.0,
                "message": f"{upstream['stage']} {upstream['status']}"}
    if _finished(step):
        return {"stage": step.stage, "status": "skipped", "seconds": 0.0, "message": "unchanged since the last run"}
    step.output.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    import os

    # the stage stops (as on SIGTERM) if its worker dies: a batch stopped by a signal to its own
    # process alone would otherwise leave the stage running, holding locks (nlospipe.cli.main)
    environment = os.environ | {PARENT_PID_VARIABLE: str(os.getpid())}
    done = subprocess.run([sys.executable, "-m", "nlospipe", *step.args], capture_output=True, text=True,
                          env=environment)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        text = (done.stdout + done.stderr).strip().splitlines()
        errors = [line for line in text if line.startswith("error:")]
        return {"stage": step.stage, "status": "failed", "seconds": seconds,
                "message": " ".join(errors or text[-3:])[:500]}
    if step.stdout_to is not None:
        step.stdout_to.write_text(done.stdout.strip().splitlines()[-1] + "\n")
    _stamp(step).write_text(json.dumps({"args": step.args, "input_ids": _input_ids(step.reads)}, indent=1))
    return {"stage": step.stage, "status": "done", "seconds": seconds, "message": ""}


def run_batch(tasks: list[CaptureTask], scheduler: str | None = None, workers: int = 2, progress=None) -> dict:
    """Run every task on Dask: ``scheduler`` (``tcp://HOST:PORT``) or a local cluster of ``workers``
    processes (one thread each). ``progress(name, stage_result)`` is called as each stage ends.
    Returns ``{"captures": {name: [stage results]}, "seconds": wall time, "workers": n}``."""
    from dask.distributed import Client, LocalCluster, as_completed

    if workers < 1:
        raise SettingsError(f"--workers must be at least 1, got {workers}")
    t0 = time.perf_counter()
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(scheduler or cluster)
    try:
        n_workers = len(client.scheduler_info(n_workers=-1).get("workers", {})) or workers
        owner = {}
        futures = []
        for task in tasks:
            previous = None
            for step in task.steps:
                future = client.submit(run_step, step, previous, pure=False,
                                       key=f"{task.name}-{step.stage}-{time.time_ns()}")
                owner[future.key] = task.name
                futures.append(future)
                previous = future
        results = {task.name: [] for task in tasks}
        for future in as_completed(futures):
            result = future.result()
            results[owner[future.key]].append(result)
            if progress is not None:
                progress(owner[future.key], result)
        order = {stage: i for i, stage in enumerate(STAGES)}
        for name in results:
            results[name].sort(key=lambda r: order[r["stage"]])
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: stop the cluster without a page of its workers' tracebacks
        import logging

        for name in ("distributed", "tornado", "asyncio"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return {"captures": results, "seconds": time.perf_counter() - t0, "workers": n_workers}
