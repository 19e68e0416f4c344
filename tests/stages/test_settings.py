"""The stage and solver settings check themselves (``strict.check_fields``): the Python API refuses
what the CLI refuses, with a SettingsError whose message starts with the field name."""

from __future__ import annotations

import re

import pytest

from nlospipe.errors import SettingsError
from nlospipe.reconstruction.problem import ReconstructSettings
from nlospipe.solvers.admm import ADMMSettings
from nlospipe.solvers.istep.heide2013 import Heide2013Settings
from nlospipe.solvers.nnls import NNLSSettings
from nlospipe.stages.calibrate import CalibrateSettings
from nlospipe.stages.capture import CaptureSettings
from nlospipe.stages.prefactor import PrefactorSettings
from nlospipe.stages.simulate import SceneSettings
from nlospipe.stages.target_images import TargetImageSettings


@pytest.mark.parametrize("make, message", [
    (lambda: ReconstructSettings(voxel_size_m=5.0), "voxel_size_m: 5.0 m is out of range (must be <= 1.0 m)"),
    (lambda: ReconstructSettings(voxel_size_m=0.0005), "voxel_size_m: 0.0005 m is out of range (must be >= 0.001 m)"),
    (lambda: ReconstructSettings(kernel="box"), "kernel: 'box' is not one of 'linear', 'gaussian'"),
    (lambda: ReconstructSettings(operator="dense"), "operator: 'dense' is not one of 'sparse', 'procedural'"),
    (lambda: ReconstructSettings(max_memory_gb=0.0), "max_memory_gb: 0.0 GB is out of range (must be > 0.0 GB)"),
    (lambda: ReconstructSettings(max_memory_gb=float("inf")), "max_memory_gb: must be finite, got inf"),
    (lambda: ReconstructSettings(pixel_bin=-1), "pixel_bin: -1 is out of range (must be >= 0; 0: auto)"),
    (lambda: ReconstructSettings(whiten=float("nan")), "whiten: must be finite, got nan"),
    (lambda: ReconstructSettings(whiten=-0.1), "whiten: -0.1 is out of range (must be >= 0.0)"),
    (lambda: ReconstructSettings(prune=1.0), "prune: 1.0 is out of range (must be < 1.0)"),
    (lambda: ReconstructSettings(coarse_factor=9), "coarse_factor: 9 is out of range (must be <= 8; 0: auto, 1: off)"),
    (lambda: ReconstructSettings(depth_substeps=9), "depth_substeps: 9 is out of range (must be <= 8; 0: auto)"),
    (lambda: ReconstructSettings(time_blur_fwhm_ns=-1.0), "time_blur_fwhm_ns: -1.0 ns is out of range"),
    (lambda: ReconstructSettings(time_model="sharp"), "time_model: 'sharp' is not one of"),
    (lambda: ReconstructSettings(solver="cg"), "solver: 'cg' is not one of 'auto', 'admm', 'nnls'"),
    (lambda: ReconstructSettings(data_support="maybe"), "data_support: 'maybe' is not one of 'auto', 'on', 'off'"),
    (lambda: ReconstructSettings(noise_model="gauss"), "noise_model: 'gauss' is not one of"),
    (lambda: ReconstructSettings(orientation="sometimes"), "orientation: 'sometimes' is not one of"),
    (lambda: ReconstructSettings(pixel_bin=2.0), "pixel_bin: expected an integer, got 2.0"),
    (lambda: ReconstructSettings(orientation="on", kernel="gaussian"), "--orientation on: "),  # several fields
    (lambda: ADMMSettings(tv_weight=-1.0), "tv_weight: -1.0 is out of range (must be >= 0.0)"),
    (lambda: ADMMSettings(rho=0.0), "rho: 0.0 is out of range (must be > 0.0)"),
    (lambda: ADMMSettings(irl1_rounds=0), "irl1_rounds: 0 is out of range (must be >= 1)"),
    (lambda: ADMMSettings(variant="fast"), "variant: 'fast' is not one of 'linearized', 'exact'"),
    (lambda: NNLSSettings(tol=1.0), "tol: 1.0 is out of range (must be < 1.0)"),
    (lambda: NNLSSettings(l1_weight=1.5), "l1_weight: 1.5 is out of range (must be <= 1.0)"),
    (lambda: NNLSSettings(facet_max_iter=0), "facet_max_iter: 0 is out of range (must be >= 1)"),
    (lambda: SceneSettings("letters", 0), "frames: 0 is out of range (must be >= 1)"),
    (lambda: SceneSettings("teapot", 1), "scene: 'teapot' is not one of 'letters', "),
    (lambda: SceneSettings("letters", 1, samples_per_voxel=0), "samples_per_voxel: 0 is out of range (must be >= 1)"),
    (lambda: PrefactorSettings(kaiser_beta=-1.0), "kaiser_beta: -1.0 is out of range (must be >= 0.0)"),
    (lambda: PrefactorSettings(tikhonov_lambda=0.0), "tikhonov_lambda: 0.0 is out of range (must be > 0.0)"),
    (lambda: PrefactorSettings(tikhonov_rule="fixed"), "tikhonov_rule: 'fixed' is not one of 'gcv', 'discrepancy'"),
    (lambda: PrefactorSettings(geometry="wall"), "geometry: 'wall' is not one of 'auto', 'calibration', 'rig'"),
    (lambda: PrefactorSettings(heide={"iterations": 5}), "heide: expected Heide2013Settings settings"),
    (lambda: Heide2013Settings(huber=0.0), "huber: 0.0 is out of range (must be > 0.0)"),
    (lambda: Heide2013Settings(iterations=0), "iterations: 0 is out of range (must be >= 1)"),
    (lambda: Heide2013Settings(lambda_res=0.0), "lambda_res: 0.0 is out of range (must be > 0.0)"),
    (lambda: CalibrateSettings(saturation_limit=80.0),
     "saturation_limit: 80.0 is out of range (must be <= 1.0; a fraction of full scale: 0.8 is 80 %)"),
    (lambda: CalibrateSettings(model="spline"), "model: 'spline' is not one of 'measured', 'harmonic'"),
    (lambda: CalibrateSettings(ambient_dn=-1.0), "ambient_dn: -1.0 DN is out of range (must be >= 0.0 DN)"),
    (lambda: CalibrateSettings(time_offset_ns=float("nan")), "time_offset_ns: must be finite, got nan"),
    (lambda: CaptureSettings(frames=0), "frames: 0 is out of range (must be >= 1)"),
    (lambda: CaptureSettings(frames=1, dark_frames=-1), "dark_frames: -1 is out of range (must be >= 0)"),
    (lambda: CaptureSettings(frames=1, outlier_sigma=-1.0), "outlier_sigma: -1.0 is out of range (must be >= 0.0)"),
    (lambda: CaptureSettings(frames=1, duty_cycle=4.0),
     "duty_cycle: 4.0 is out of range (must be < 1.0; a fraction: 0.03 is 3 %)"),
    (lambda: CaptureSettings(frames=1, duty_cycle=0.0), "duty_cycle: 0.0 is out of range (must be > 0.0"),
    (lambda: CaptureSettings(frames=1, device="gpu"), "device: 'gpu' is not one of 'sim', 'usb'"),
    (lambda: CaptureSettings(frames=1, device="sim", scene="teapot"), "scene: 'teapot' is not one of 'letters', "),
    (lambda: CaptureSettings(frames=1, samples_per_voxel=0), "samples_per_voxel: 0 is out of range (must be >= 1)"),
    (lambda: CaptureSettings(frames=1, shutters_us=(100, 100)), "the shutter list repeats a value"),  # several
    (lambda: TargetImageSettings(rows=1), "rows: 1 is out of range (must be >= 2)"),
    (lambda: TargetImageSettings(fill=0.99), "fill: 0.99 is out of range (must be <= 0.95)"),
    (lambda: TargetImageSettings(noise=-0.1), "noise: -0.1 is out of range (must be >= 0.0)"),
    (lambda: TargetImageSettings(spot=(0.0, 0.0)), "spot: expected 3 values, got 2"),
])
def test_settings_refuse_what_the_cli_refuses(make, message):
    with pytest.raises(SettingsError, match="^" + re.escape(message)):
        make()


def test_defaults_and_the_cli_limits_are_accepted():
    for make in (ReconstructSettings, ADMMSettings, NNLSSettings, PrefactorSettings, Heide2013Settings,
                 CalibrateSettings, TargetImageSettings):
        make()
    SceneSettings("letters", 1)
    CaptureSettings(frames=1)
    ReconstructSettings(voxel_size_m=0.001, prune=0.0, coarse_factor=8, depth_substeps=8, whiten=0.0,
                        time_blur_fwhm_ns=0.0, pixel_bin=0)
    ReconstructSettings(voxel_size_m=1.0, prune=0.999)
    NNLSSettings(max_iter=200_000, l1_weight=1.0, tol=0.0)  # NNLS's iteration limit is not bounded above
    CaptureSettings(frames=1, device="usb", scene="any label")  # a usb capture's scene is only a label
    CalibrateSettings(saturation_limit=1.0, time_offset_ns=-3.0)
