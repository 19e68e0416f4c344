"""PMD measurements of light transport we did not compute: a transient store seen through a rig's sensor.

A ``transient`` store (an imported render, or our own exact transient) holds, per wall sample ``n``,
the light ``i_n(t_j)`` arriving in time bins ``t_j`` of total path time. Seen by the PMD sensor of a
rig ``R``, each measurement ``m`` (frequency, phase) of that sample reads the mean difference signal

    D_nm = s sum_j c_m(t_j) i_n(t_j)        [electrons per frame]

with ``c_m`` the rig's *continuous* correlation (:func:`nlospipe.forward.correlation.correlation_for_rig`)
sampled at the transient's own bin centres, not the binned ``C`` that ``reconstruct`` uses, and ``s``
the scale that turns the store's units into signal electrons per frame (:func:`signal_scale`). The
tap noise, ambient light and ADC of ``R`` are then drawn by :func:`nlospipe.simulator.rig_sim.add_noise`,
exactly as for a scene the simulator renders itself.

The geometry is the transient's (its wall samples, laser and camera positions, hidden-volume box);
the sensor, modulation, correlation, laser power and pulse, and ambient light are ``R``'s
(:func:`merged_rig`). Each wall sample becomes one pixel at its ``pixel_index``; the capture keeps
the samples' wall points as a measured wall map (:class:`nlospipe.rig.geometry.WallMap`), so the
reconstruction uses the true sample positions, not the rig's pinhole model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe.errors import SettingsError
from nlospipe.forward.correlation import correlation_for_rig
from nlospipe.forward.radiometry import ambient_electrons, vignetting
from nlospipe.rig.config import Rig, rig_from_dict
from nlospipe.simulator.rig_sim import RenderedScene

DEFAULT_SIGNAL_ELECTRONS = 800.0
"""Mean signal electrons per wall sample per frame given to a transient in arbitrary units: the paper
rig's own ``letters`` scene yields 795 (``simulate capture --scene letters``, metadata
``mean_signal_electrons``), so an imported render is about as bright as the simulated paper capture."""

OUTSIDE_WINDOW_LIMIT = 0.01
"""Largest fraction of the transient's light that may arrive outside the rig's time window."""

SENSOR_SECTIONS = ("pmd", "sensor", "ambient")
"""Rig sections the sensor rig supplies whole; from its laser section it supplies the power, the
wavelength and the pulse (the modulation), the transient keeps the laser's position and spot."""

LASER_SOURCE_KEYS = ("optical_power_w", "wavelength_nm", "pulse_fwhm_ns")


def merged_rig(transient_rig: dict, sensor_rig: Rig) -> Rig:
    """The transient's geometry with ``sensor_rig``'s PMD sensor, modulation, laser source and ambient light."""
    plain = dict(transient_rig)
    sensor = sensor_rig.to_dict()
    for section in SENSOR_SECTIONS:
        plain[section] = sensor[section]
    plain["laser"] = dict(plain["laser"]) | {key: sensor["laser"][key] for key in LASER_SOURCE_KEYS}
    plain["name"] = f"{transient_rig.get('name', 'transient')}+{sensor.get('name', 'sensor')}"
    plain["description"] = (f"geometry of {transient_rig.get('name', 'the transient')!r}, PMD sensor and light "
                            f"source of {sensor.get('name', 'the sensor rig')!r}")
    return rig_from_dict(plain)


def signal_scale(transient: np.ndarray, calibrated_units: bool, signal_electrons: float | None) -> float:
    """Electrons per frame per unit of the transient store.

    ``signal_electrons`` (mean signal electrons per wall sample per frame) sets it when given; a
    transient in calibrated units (electrons per frame per bin, our simulator's) keeps its units
    (scale 1); one in arbitrary units (an imported render) gets :data:`DEFAULT_SIGNAL_ELECTRONS`.
    """
    if signal_electrons is not None and not signal_electrons > 0:
        raise SettingsError(f"--signal-electrons must be positive, got {signal_electrons}")
    mean = float(np.mean(np.sum(transient, axis=1, dtype=np.float64)))
    if not mean > 0:
        raise SettingsError("the transient holds no light (its mean per-sample sum is not positive)")
    if signal_electrons is None:
        if calibrated_units:
            return 1.0
        signal_electrons = DEFAULT_SIGNAL_ELECTRONS
    return signal_electrons / mean


def radiometric_ratio(source_rig: Rig, rig: Rig, source_metadata: dict) -> float:
    """Electrons under ``rig`` per electron of a calibrated transient recorded under ``source_rig``:
    the ratio of the rigs' signal constants (laser power, wall albedo, pixel, lens, quantum
    efficiency, integration time; :func:`nlospipe.forward.radiometry.signal_constant`), and, when
    the transient records the exposure it was taken at (``integration_time_ms``, a pre-factored
    device capture), its source rig's integration time over that exposure."""
    from nlospipe.forward.radiometry import signal_constant

    ratio = signal_constant(rig) / signal_constant(source_rig)
    recorded = source_metadata.get("integration_time_ms")
    if isinstance(recorded, (int, float)) and recorded > 0:
        ratio *= source_rig.settings.sensor.integration_time_ms / float(recorded)
    return ratio


def rebin(values: np.ndarray, time_ns: np.ndarray, edges_ns: np.ndarray) -> np.ndarray:
    """Sum the bins of ``values`` (N, T) centred at ``time_ns`` (uniform step) into the bins with
    ``edges_ns`` (K + 1,), each source bin split over the target bins by the length it overlaps."""
    step = float(np.median(np.diff(time_ns))) if len(time_ns) > 1 else 1.0
    lo, hi = time_ns - step / 2, time_ns + step / 2
    overlap = np.clip(np.minimum(hi[None, :], edges_ns[1:, None]) - np.maximum(lo[None, :], edges_ns[:-1, None]),
                      0.0, None) / step                                          # (K, T)
    return values @ overlap.T


@dataclass
class TransientInput:
    """What :func:`render_from_transient` reads from a transient store (arrays only)."""

    transient: np.ndarray      # (N, T) store units per bin
    time_ns: np.ndarray        # (T,) bin centres, total path time
    pixel_index: np.ndarray    # (N, 2) (row, column)
    wall_points: np.ndarray    # (N, 3) m
    wall_normals: np.ndarray   # (N, 3)


def render_from_transient(rig: Rig, data: TransientInput, scale: float, ambient: bool,
                          truth: dict | None = None) -> RenderedScene:
    """The mean PMD signals of ``data`` through ``rig`` (the merged rig), in the layout
    :func:`nlospipe.simulator.rig_sim.add_noise` reads; samples in row-major order of their pixels.

    Refuses a transient whose light falls outside the rig's time window (beyond
    :data:`OUTSIDE_WINDOW_LIMIT`): the capture would hold light the binned ``C`` cannot model.
    """
    cam = rig.settings.camera
    pmd = rig.settings.pmd
    rows, cols = data.pixel_index[:, 0].astype(np.int64), data.pixel_index[:, 1].astype(np.int64)
    if rows.min() < 0 or cols.min() < 0 or rows.max() >= cam.height_px or cols.max() >= cam.width_px:
        raise SettingsError(f"the transient's pixel_index leaves the {cam.height_px} x {cam.width_px} image of its rig")
    order = np.lexsort((cols, rows))
    flat = rows[order] * cam.width_px + cols[order]
    if np.any(np.diff(flat) == 0):
        raise SettingsError("the transient has two samples at the same pixel")
    light = data.transient[order].astype(np.float64) * scale
    step = pmd.time_step_ns
    edges = np.concatenate([pmd.time_ns - step / 2, [pmd.time_ns[-1] + step / 2]])
    total = float(light.sum())
    inside = (data.time_ns >= edges[0]) & (data.time_ns <= edges[-1])
    outside = float(light[:, ~inside].sum()) / total if total > 0 else 0.0
    if outside > OUTSIDE_WINDOW_LIMIT:
        raise SettingsError(
            f"{outside:.1%} of the transient's light arrives outside the rig's time window "
            f"({edges[0]:.2f} to {edges[-1]:.2f} ns of total path time; the transient spans "
            f"{data.time_ns[0]:.2f} to {data.time_ns[-1]:.2f} ns): choose a rig whose [pmd] window covers it")
    correlation = correlation_for_rig(rig).sample(data.time_ns)                # (M, T)
    difference = light @ correlation.T
    gain = vignetting(rig)[rows[order], cols[order]]
    ambient_e = gain * ambient_electrons(rig) if ambient else np.zeros(len(order))
    return RenderedScene(np.stack([rows[order], cols[order]], axis=1).astype(np.int32),
                         data.wall_points[order], data.wall_normals[order],
                         rebin(light, data.time_ns, edges).astype(np.float32), difference,
                         light.sum(axis=1), ambient_e, truth or {}, 0)
