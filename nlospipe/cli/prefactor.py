"""``nlospipe prefactor``: recover the transient image from a capture and a calibration (h = C i)."""

from __future__ import annotations

from pathlib import Path

import typer

from nlospipe.cli.common import NO_VERIFY_HELP, OUTPUT_HELP, OVERWRITE_HELP, user_errors, with_flag_names


@user_errors
def prefactor(
    capture: Path = typer.Argument(..., help="capture store (PMD measurements per pixel)"),
    calibration: Path = typer.Option(..., "--calibration", help="calibration store (from 'nlospipe calibrate' or "
                                                                "'simulate correlation')"),
    output: Path = typer.Option(..., "-o", "--output", help=OUTPUT_HELP),
    method: str = typer.Option("tikhonov", "--method", help="tikhonov (SVD, GCV-chosen lambda; default: its "
                                                             "weighted transient reconstructs as the joint C P solve, "
                                                             "docs/benchmarks.md), heide2013 (Huber priors, "
                                                             "primal-dual) or lin2014 (windowed inverse Fourier)"),
    iterations: int = typer.Option(50, "--iterations", help="heide2013: primal-dual iterations"),
    lambda_t: float = typer.Option(5.0, "--lambda-t", help="heide2013: weight of the temporal Huber prior"),
    lambda_s: float = typer.Option(0.3, "--lambda-s", help="heide2013: weight of the spatial Huber prior"),
    lambda_res: float = typer.Option(1.0, "--lambda-res", help="heide2013: weight of the data term (chi-square units)"),
    huber: float = typer.Option(0.05, "--huber",
                                help="heide2013: Huber threshold, in units of a typical transient peak"),
    tol: float = typer.Option(1e-3, "--tol", help="heide2013: relative primal and dual residual to stop at"),
    tikhonov_lambda: float = typer.Option(None, "--tikhonov-lambda",
                                          help="tikhonov: lambda relative to the largest singular value of C "
                                               "(default: chosen by --tikhonov-rule)"),
    tikhonov_rule: str = typer.Option("gcv", "--tikhonov-rule", help="tikhonov: gcv or discrepancy"),
    kaiser_beta: float = typer.Option(6.0, "--kaiser-beta", help="lin2014: Kaiser window beta"),
    geometry: str = typer.Option("auto", "--geometry",
                                 help="wall points from the calibration's calibrated map (auto: when it has one; "
                                      "calibration: required), else the capture's own map or the rig's (rig: never "
                                      "the calibration's)"),
    no_verify: bool = typer.Option(False, "--no-verify", metavar="", help=NO_VERIFY_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", metavar="", help=OVERWRITE_HELP),
):
    """Solve h = C i for every pixel; write a transient store (electrons per frame per time bin)."""
    from nlospipe.cli.display import RichProgress, console
    from nlospipe.errors import SettingsError
    from nlospipe.solvers.istep.heide2013 import Heide2013Settings
    from nlospipe.stages.prefactor import PrefactorSettings
    from nlospipe.stages.prefactor import prefactor as run

    try:
        heide = Heide2013Settings(lambda_res, lambda_t, lambda_s, huber, iterations, tol)
    except ValueError as exc:
        raise SettingsError(with_flag_names(str(exc), {
            "iterations": "--iterations", "lambda_res": "--lambda-res", "lambda_t": "--lambda-t",
            "lambda_s": "--lambda-s", "tol": "--tol", "huber": "--huber"})) from exc
    try:
        settings = PrefactorSettings(method, tikhonov_lambda, tikhonov_rule, kaiser_beta, heide, geometry)
    except ValueError as exc:
        raise SettingsError(with_flag_names(str(exc), {"method": "--method", "tikhonov_lambda": "--tikhonov-lambda",
                                                       "tikhonov_rule": "--tikhonov-rule",
                                                       "kaiser_beta": "--kaiser-beta",
                                                       "geometry": "--geometry"})) from exc
    summary = run(capture, output, calibration, settings, overwrite, RichProgress())
    state = "" if summary["converged"] is None else (
        ", converged" if summary["converged"] else ", stopped at its iteration limit")
    console.print(f"wrote transient store {summary['output']} ({summary['method']}: relative residual "
                  f"{summary['relative_residual']:.4g}, {summary['seconds']:.2f} s{state}, "
                  f"{summary['masked_pixels']} masked pixels)")
