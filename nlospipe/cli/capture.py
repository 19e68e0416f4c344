"""``nlospipe capture``: acquire a capture (or calibration capture) from the devices or their emulators."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from nlospipe.cli.common import OUTPUT_HELP, RIG_HELP, load_rig_option, user_errors, with_flag_names


@user_errors
def capture(
    device: str = typer.Option(..., "--device", help="usb: the modulation unit (serial) and the ToF camera (USB); "
                                                      "sim: the same drivers against emulated devices"),
    rig: Path = typer.Option(..., "--rig", help=RIG_HELP),
    output: Path = typer.Option(..., "-o", "--output",
                                help=OUTPUT_HELP + "; written in place, one frequency at a time"),
    frames: int = typer.Option(10, "--frames", help="frames averaged per measurement"),
    calibration: bool = typer.Option(False, "--calibration",
                                     metavar="", help="record the calibration delay sweep of the directly lit patch "
                                          "(a calibration_capture store)"),
    scene: Optional[str] = typer.Option(None, "--scene", help="sim: hidden scene the emulated camera sees (default "
                                                              "letters); usb: a label recorded with the capture"),
    shutter_us: Optional[list[int]] = typer.Option(None, "--shutter-us",
                                                   help="laser shutter per sub-frame, us (3-1920); repeat for HDR; "
                                                        "default: the rig's integration time, capped at 1920"),
    dark_frames: Optional[int] = typer.Option(None, "--dark-frames",
                                              help="laser-off frames per frequency (default 0; calibration: --frames)"),
    duty_cycle: Optional[float] = typer.Option(None, "--duty-cycle",
                                               help="laser duty cycle to pace frames for, a fraction: 0.03 is 3 % "
                                                    "(default: 0.99 x the modulation unit's limit, 0.04 for the "
                                                    "paper's unit)"),
    outlier_sigma: float = typer.Option(6.0, "--outlier-sigma", help="reject frames this many standard errors "
                                                                      "from the median frame (0: keep all)"),
    seed: int = typer.Option(0, "--seed", help="sim: noise seed of the emulated camera and the scene sampling"),
    ambient: bool = typer.Option(True, "--ambient/--no-ambient", metavar="", help="sim: ambient room light on or off"),
    samples_per_voxel: int = typer.Option(4, "--samples-per-voxel", help="sim: surface samples per voxel edge"),
    modulation_profile: Optional[Path] = typer.Option(None, "--modulation-profile",
                                                      help="modulation unit profile (default "
                                                           "calib/devices/modulation-unit.toml)"),
    camera_profile: Optional[Path] = typer.Option(None, "--camera-profile",
                                                  help="camera profile (default calib/devices/tof-camera.toml)"),
    port: Optional[str] = typer.Option(None, "--port", help="usb: serial port of the modulation unit (overrides "
                                                            "the profile)"),
    sim_fault: Optional[list[str]] = typer.Option(None, "--sim-fault",
                                                  help="sim: inject a fault KIND\\[@AT]\\[xCOUNT], e.g. "
                                                       "usb-disconnect@40, serial-timeout@10x5, short-frame@7, "
                                                       "corrupt-header@7, usb-absent, serial-absent "
                                                       "(see docs/devices.md)"),
    resume: bool = typer.Option(False, "--resume", metavar="", help="continue the partial store at -o, or an "
                                                        "interrupted --overwrite of it (same options); starts a new "
                                                        "capture if there is none"),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   metavar="", help="replace an existing store at -o: the new capture is written "
                                        "beside it (-o with '.new' appended) and replaces it only when complete"),
):
    """Sweep frequencies x phases (x shutters) on the devices and write each finished frequency at once.

    Ctrl-C or a device fault leaves a valid partial store; the same command with --resume continues it.
    """
    from nlospipe.cli.display import RichProgress, console
    from nlospipe.errors import SettingsError
    from nlospipe.stages.capture import (
        CaptureInterrupted,
        CaptureSettings,
        preflight,
        run_capture,
        sim_devices,
        usb_devices,
    )

    if resume and overwrite:
        raise SettingsError("give --resume or --overwrite, not both")
    if calibration and scene is not None:
        raise SettingsError("--calibration records the directly lit patch; --scene does not apply")
    if device == "usb" and sim_fault:
        raise SettingsError("--sim-fault needs --device sim")
    if device == "sim" and port is not None:
        raise SettingsError("--port is for --device usb")
    if device == "sim":
        if not calibration and scene is None:
            scene = "letters"
        if calibration and samples_per_voxel < 1:  # not recorded for a calibration, but refused all the same
            raise SettingsError(f"--samples-per-voxel: {samples_per_voxel} is out of range (must be >= 1)")
        sim = dict(seed=seed, ambient=ambient, samples_per_voxel=None if calibration else samples_per_voxel)
    else:
        sim = {}
    try:
        settings = CaptureSettings(frames=frames, calibration=calibration, shutters_us=tuple(shutter_us or ()),
                                   dark_frames=dark_frames, duty_cycle=duty_cycle, outlier_sigma=outlier_sigma,
                                   device=device, scene=scene, **sim)
    except ValueError as exc:
        message = with_flag_names(str(exc), {"frames": "--frames", "dark_frames": "--dark-frames",
                                             "duty_cycle": "--duty-cycle", "outlier_sigma": "--outlier-sigma",
                                             "device": "--device", "scene": "--scene", "seed": "--seed",
                                             "samples_per_voxel": "--samples-per-voxel",
                                             "shutters_us": "--shutter-us"}, leading_only=True)
        raise SettingsError(with_flag_names(message, {"the shutter list": "the --shutter-us list"})) from exc
    rig_loaded = load_rig_option(rig)
    if not calibration:
        from nlospipe.rig.geometry import time_window_note

        note = time_window_note(rig_loaded)
        if note:
            console.print(note, markup=False)
    kind = "calibration_capture" if calibration else "capture"
    state = preflight(rig_loaded, settings, output, resume=resume, overwrite=overwrite)
    if resume and state == "complete":
        console.print(f"{kind} store {output}: already complete; nothing to resume")
        return
    progress = RichProgress()
    if device == "sim":
        from nlospipe.devices.emulators.faults import parse_faults

        faults = parse_faults(sim_fault)
        devices, rendered = sim_devices(rig_loaded, settings, modulation_profile, camera_profile, faults, progress)
    else:
        devices, rendered = usb_devices(rig_loaded, modulation_profile, camera_profile, port), None
    try:
        result = run_capture(rig_loaded, settings, output, devices, resume=resume, overwrite=overwrite,
                             progress=progress, rendered=rendered)
    except CaptureInterrupted as exc:
        from rich.markup import escape

        console.print(f"[bold red]{'terminated (SIGTERM)' if exc.terminated else 'interrupted'}[/]: "
                      f"{escape(exc.message)}")
        raise typer.Exit(143 if exc.terminated else 130) from None
    if result.note:
        console.print(f"{kind} store {result.path}: {result.note}")
        return
    console.print(f"wrote {kind} store {result.path}: {result.written_now} of {result.frequencies_total} frequencies "
                  f"this run, {result.retries} device retries, {result.seconds:.1f} s")
