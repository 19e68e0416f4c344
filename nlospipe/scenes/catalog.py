"""The named hidden scenes, laid out relative to the rig's hidden-volume box.

Every scene is a list of continuous surfaces (:mod:`nlospipe.scenes.surfaces`) placed in
the box ``[x_min, x_max] x [y_min, y_max] x [z_min, z_max]`` (metres; z is depth from the
wall). Lateral sizes scale with the box, so the same scene fits the paper rig and the
small test rig; the letters keep the paper's 0.75 m depth gap on every box deep enough.

=============  ============================================================================
``letters``    white cardboard (albedo 0.9) L and F, F 0.75 m behind L (paper Figs. 1, 8)
``albedo``     a flat board at mid-depth with a 3 x 3 checker of albedo 0.9 / 0.3 (Fig. 3)
``albedo_depth`` three boards at three depths with albedos 0.9, 0.6, 0.3 (Fig. 4)
``mirror``     a compact strong reflector: a square of 0.1 x box width, effective albedo 3
               (a Lambertian stand-in for a retro-reflective patch; no specular lobe)
``tilted``     a board slanted 30 degrees about the vertical axis
``heightfield`` a smooth random height field (three sinusoids, seeded)
``sphere``     a sphere of albedo 0.8 and radius 0.13 x box width, its front at 0.15 of the box depth
``empty``      nothing: every measurement is noise and ambient light
=============  ============================================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nlospipe import streams
from nlospipe.errors import SettingsError
from nlospipe.scenes.surfaces import HeightField, Rectangle, Sphere

SCENES = ("letters", "albedo", "albedo_depth", "mirror", "tilted", "heightfield", "sphere", "empty")

LETTER_DEPTH_GAP_M = 0.75
"""Depth between the L and the F (paper Fig. 8: 0.75 m true)."""


@dataclass(frozen=True)
class Box:
    """The hidden-volume box, metres."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo

    def at(self, fx: float, fy: float) -> tuple[float, float]:
        """The (x, y) point at fractions (fx, fy) of the box's lateral extent."""
        return float(self.lo[0] + fx * self.size[0]), float(self.lo[1] + fy * self.size[1])

    def depth(self, fz: float) -> float:
        return float(self.lo[2] + fz * self.size[2])


def _letter_l(box: Box, fx0: float, fx1: float, depth: float, stroke: float, albedo: float):
    x0, y0 = box.at(fx0, 0.3)
    x1, y1 = box.at(fx1, 0.7)
    return [Rectangle(x0, x0 + stroke, y0 + stroke, y1, depth, albedo),   # stem above the foot
            Rectangle(x0, x1, y0, y0 + stroke, depth, albedo)]            # foot


def _letter_f(box: Box, fx0: float, fx1: float, depth: float, stroke: float, albedo: float):
    x0, y0 = box.at(fx0, 0.3)
    x1, y1 = box.at(fx1, 0.7)
    ym = 0.5 * (y0 + y1)
    xm = x0 + 0.75 * (x1 - x0)
    return [Rectangle(x0, x0 + stroke, y0, y1 - stroke, depth, albedo),   # stem below the top bar
            Rectangle(x0, x1, y1 - stroke, y1, depth, albedo),            # top bar
            Rectangle(x0 + stroke, xm, ym - stroke / 2, ym + stroke / 2, depth, albedo)]  # middle bar


def _checker(x0, x1, y0, y1, bright, dark, cells=3):
    def albedo(x, y):
        ix = np.clip(((x - x0) / (x1 - x0) * cells).astype(int), 0, cells - 1)
        iy = np.clip(((y - y0) / (y1 - y0) * cells).astype(int), 0, cells - 1)
        return np.where((ix + iy) % 2 == 0, bright, dark)
    return albedo


def _sinusoid_field(box: Box, rng: np.random.Generator):
    """Depth = centre + sum of three sinusoids with wavelengths 0.6-1.2 x box width, total amplitude 15 % of depth."""
    centre = box.depth(0.5)
    width = float(min(box.size[0], box.size[1]))
    amplitude = 0.15 * float(box.size[2]) / 3
    wavelength = width * rng.uniform(0.6, 1.2, 3)
    angle = rng.uniform(0, np.pi, 3)
    k = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)  # (3, 2)
    phase = rng.uniform(0, 2 * np.pi, 3)

    def depth(x, y):
        arg = k[:, 0, None] * x[None] + k[:, 1, None] * y[None] + phase[:, None]
        return centre + amplitude * np.sin(arg).sum(axis=0)

    def gradient(x, y):
        arg = k[:, 0, None] * x[None] + k[:, 1, None] * y[None] + phase[:, None]
        cos = amplitude * np.cos(arg)
        return (k[:, 0, None] * cos).sum(axis=0), (k[:, 1, None] * cos).sum(axis=0)

    return depth, gradient


def build_scene(name: str, box_lo, box_hi, seed: int = 0) -> list:
    """The surfaces of scene ``name`` inside the box ``[box_lo, box_hi]`` (metres)."""
    box = Box(np.asarray(box_lo, float), np.asarray(box_hi, float))
    width = float(box.size[0])
    if name == "letters":
        gap = min(LETTER_DEPTH_GAP_M, 0.8 * float(box.size[2]))
        near = box.depth(0.5) - gap / 2
        stroke = 0.08 * width
        return (_letter_l(box, 0.1, 0.4, near, stroke, 0.9)
                + _letter_f(box, 0.55, 0.9, near + gap, stroke, 0.9))
    if name == "albedo":
        (x0, y0), (x1, y1) = box.at(0.2, 0.2), box.at(0.8, 0.8)
        return [Rectangle(x0, x1, y0, y1, box.depth(0.5), _checker(x0, x1, y0, y1, 0.9, 0.3))]
    if name == "albedo_depth":
        surfaces = []
        for i, (albedo, fz) in enumerate(((0.9, 0.2), (0.6, 0.5), (0.3, 0.8))):
            (x0, y0), (x1, y1) = box.at(0.15 + 0.25 * i, 0.25), box.at(0.35 + 0.25 * i, 0.75)
            surfaces.append(Rectangle(x0, x1, y0, y1, box.depth(fz), albedo))
        return surfaces
    if name == "mirror":
        half = 0.05 * width
        xc, yc = box.at(0.5, 0.5)
        return [Rectangle(xc - half, xc + half, yc - half, yc + half, box.depth(0.4), 3.0)]
    if name == "tilted":
        (x0, y0), (x1, y1) = box.at(0.25, 0.25), box.at(0.75, 0.75)
        return [Rectangle(x0, x1, y0, y1, box.depth(0.5), 0.8, tilt_deg=30.0)]
    if name == "heightfield":
        depth, gradient = _sinusoid_field(box, streams.stream(seed, streams.HEIGHT_FIELD))
        (x0, y0), (x1, y1) = box.at(0.15, 0.15), box.at(0.85, 0.85)
        return [HeightField(x0, x1, y0, y1, depth, gradient, 0.8)]
    if name == "sphere":
        radius = 0.13 * min(width, float(box.size[1]))
        xc, yc = box.at(0.5, 0.5)
        return [Sphere(xc, yc, box.depth(0.15) + radius, radius, 0.8)]
    if name == "empty":
        return []
    raise SettingsError(f"unknown scene {name!r}; choose one of: {', '.join(SCENES)}")
