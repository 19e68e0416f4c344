"""``nlospipe bench``: measured speed against error on the simulated rig."""

from __future__ import annotations

from pathlib import Path

import typer

from nlospipe.cli.common import user_errors


@user_errors
def bench(
    workload: str = typer.Argument("small", help="small (seconds), paper (165x120 px, 5 cm voxels), fine (2.5 cm) or "
                                   "validation (the independent renders of ../shared/validation; configs default, "
                                   "points, admm, fbp)"),
    validation_dir: Path = typer.Option(None, "--validation-dir", help="validation: folder of SCENE.hdf5 and "
                                        "SCENE.truth.npz (default: ../shared/validation beside the checkout)"),
    output: Path = typer.Option(Path("run/bench"), "-o", "--output",
                                help="folder for the simulated stores and results"),
    configs: str = typer.Option(None, "--configs",
                                help="comma-separated: full, prefactored (tikhonov prefactor + P), fast (preset), fbp "
                                     "(baseline), c2f (coarse-to-fine: solve at twice the voxel edge, then only near "
                                     "the coarse surface), precond (full with --precondition); default "
                                     "full,prefactored,fast,fbp (validation: default,points,admm,fbp, points = default "
                                     "with --orientation off; also wall1 = default with --pixel-bin 1, pmd = the "
                                     "render measured by the paper rig's PMD sensor and reconstructed from C P)"),
    scenes: str = typer.Option(None, "--scenes", help="comma-separated scenes (default: the workload's)"),
    scaling: bool = typer.Option(False, "--scaling", metavar="",
                                 help="also time P against pixels, voxels and time bins"),
    ytal_python: Path = typer.Option(None, "--ytal-python", help="validation: the Python of y-tal's own "
                                     "environment, to time y-tal's bp and fbp on each scene beside ours (default: "
                                     ".venv-ytal/bin/python in the checkout, where it exists; set-up in "
                                     "scripts/bench_ytal.py)"),
    no_peers: bool = typer.Option(False, "--no-peers", metavar="", help="validation: leave y-tal out"),
):
    """Run a workload and print wall time (s), peak memory (MB), operator size and accuracy per configuration."""
    from rich.console import Console
    from rich.table import Table

    from nlospipe.cli.display import RichProgress
    from nlospipe.errors import SettingsError
    from nlospipe.stages.bench import CONFIGS, bandwidth_lines, run_bench, save

    if workload == "validation":
        return _validation(output, configs, scenes, validation_dir, _peer_python(ytal_python, no_peers))
    configs = configs or "full,prefactored,fast,fbp"
    chosen = tuple(c.strip() for c in configs.split(",") if c.strip())
    unknown = [c for c in chosen if c not in CONFIGS]
    if unknown or not chosen:
        raise SettingsError(f"--configs: unknown {unknown}; choose from {', '.join(CONFIGS)}")
    scene_list = tuple(s.strip() for s in scenes.split(",")) if scenes else None
    console = Console(stderr=False, width=160, highlight=False)
    result = run_bench(workload, output, chosen, scene_list, scaling, RichProgress())
    json_path = output / workload / "bench.json"
    png_path = output / workload / "bench.png"
    save(result, json_path, png_path)
    table = Table(title=f"nlospipe bench {workload} on {result.machine}")
    for column in ("scene", "config", "prefactor s", "coarse s", "model s", "solve s", "peak MB", "P MB", "median m",
                   "p90 m", "<=15 cm", "recall", "false pos", "albedo err"):
        table.add_column(column, justify="right")
    for row in result.rows:
        m = row["metrics"]
        fmt = lambda v, spec: "-" if v is None or v != v else format(v, spec)  # noqa: E731
        table.add_row(row["scene"], row["config"], fmt(row["seconds_prefactor"], ".1f"),
                      fmt(row.get("seconds_coarse"), ".1f"), fmt(row["seconds_model"], ".1f"),
                      fmt(row["seconds_solve"], ".1f"), fmt(row["peak_rss_mb"], ".0f"), fmt(row["operator_mb"], ".0f"),
                      fmt(m.get("depth_median_m"), ".3f"), fmt(m.get("depth_p90_m"), ".3f"),
                      fmt(m.get("within_15cm"), ".2f"), fmt(m.get("recall"), ".2f"),
                      fmt(m.get("false_positive_rate"), ".2f"), fmt(m.get("albedo_rel_error"), ".3f"))
    console.print(table)
    bw = result.bandwidth
    for line in bandwidth_lines(bw):
        console.print(line)
    if result.scaling:
        scale = Table(title="cost of P against problem size")
        for column in ("axis", "patches", "voxels", "bins", "nnz", "MB", "build s", "forward s", "adjoint s"):
            scale.add_column(column, justify="right")
        for r in result.scaling:
            scale.add_row(r["axis"], str(r["patches"]), str(r["voxels"]), str(r["time_bins"]), str(r["nnz"]),
                          f"{r['matrix_mb']:.0f}", f"{r['build_s']:.2f}", f"{r['forward_s']:.3f}",
                          f"{r['adjoint_s']:.3f}")
        console.print(scale)
    console.print(f"wrote {json_path} and {png_path}")


def _peer_python(explicit: Path | None, no_peers: bool) -> Path | None:
    """The interpreter that runs y-tal for ``bench validation``, or None (with a note) for none."""
    from nlospipe.errors import SettingsError
    from nlospipe.stages.validation import PEER_PYTHON

    if no_peers:
        if explicit is not None:
            raise SettingsError("--ytal-python and --no-peers contradict each other; pass one")
        return None
    if explicit is not None:
        if not explicit.is_file():
            raise SettingsError(f"--ytal-python: {str(explicit)!r} is not a file (the Python of y-tal's environment, "
                                f"e.g. .venv-ytal/bin/python)")
        return explicit
    if PEER_PYTHON.is_file():
        return PEER_PYTHON
    typer.echo(f"note: y-tal not found at {PEER_PYTHON}: its bp and fbp are left out (set-up in "
               f"scripts/bench_ytal.py, or pass --ytal-python)", err=True)
    return None


def _validation(output: Path, configs: str | None, scenes: str | None, folder: Path | None,
                peer_python: Path | None) -> None:
    """``bench validation``: the table of :func:`nlospipe.stages.validation.run_validation`."""
    from rich.console import Console
    from rich.table import Table

    from nlospipe.cli.display import RichProgress
    from nlospipe.stages.bench import save_json
    from nlospipe.stages.validation import DEFAULT_CONFIGS, SCENES, run_validation

    chosen = tuple(c.strip() for c in (configs or ",".join(DEFAULT_CONFIGS)).split(",") if c.strip())
    scene_list = tuple(s.strip() for s in scenes.split(",")) if scenes else SCENES
    result = run_validation(output, chosen, scene_list, folder, RichProgress(), peer_python)
    json_path = output / "validation" / "bench.json"
    save_json(result, json_path)
    console = Console(stderr=False, width=160, highlight=False)
    table = Table(title=f"nlospipe bench validation on {result.machine}")
    for column in ("scene", "config", "solver", "model s", "solve s", "peak MB", "recall 10 cm", "false pos",
                   "of them far", "signed median m", "oracle recall", "oracle false pos"):
        table.add_column(column, justify="right")
    fmt = lambda v, spec: "-" if v is None or v != v else format(v, spec)  # noqa: E731
    for row in result.rows:
        m = row["metrics"]
        table.add_row(row["scene"], row["config"], row["solver"], fmt(row["seconds_model"], ".1f"),
                      fmt(row["seconds_solve"], ".1f"), fmt(row["peak_rss_mb"], ".0f"), fmt(m["recall_10cm"], ".2f"),
                      fmt(m["false_positive_rate"], ".3f"), fmt(m.get("false_positive_far_rate"), ".3f"),
                      fmt(m["depth_signed_median_m"], "+.3f"),
                      fmt(m["oracle_recall_10cm"], ".2f"), fmt(m["oracle_false_positive_rate"], ".3f"))
    console.print(table)
    if result.peers:
        peers = Table(title="y-tal (own processes): seconds cold (first run in a fresh process) / warm (a second run)")
        for column in ("scene", "method", "cold s", "warm s", "recall 10 cm", "false pos", "oracle recall",
                       "oracle false pos"):
            peers.add_column(column, justify="right")
        for p in result.peers:
            peers.add_row(p["scene"], p["method"], f"{p['seconds']:.1f}", fmt(p.get("seconds_warm"), ".1f"),
                          f"{p['recall_10cm']:.2f}", f"{p['false_positive_rate']:.3f}",
                          f"{p['oracle_recall_10cm']:.2f}", f"{p['oracle_false_positive_rate']:.3f}")
        console.print(peers)
    if result.ratios:
        ratios = Table(title="time of default (model + solve) over y-tal's (solve), cold to cold and warm to warm")
        for column in ("scene", "default cold s", "default warm s", "/ bp cold", "/ bp warm", "/ fbp cold",
                       "/ fbp warm"):
            ratios.add_column(column, justify="right")
        for r in result.ratios:
            ratios.add_row(r["scene"], f"{r['seconds']:.1f}", fmt(r["seconds_warm"], ".1f"),
                           fmt(r.get("ratio_bp"), ".2f"), fmt(r.get("ratio_bp_warm"), ".2f"),
                           fmt(r.get("ratio_fbp"), ".2f"), fmt(r.get("ratio_fbp_warm"), ".2f"))
        console.print(ratios)
    if result.peer_note:
        console.print(f"note: {result.peer_note}")
    console.print(f"wrote {json_path}")
