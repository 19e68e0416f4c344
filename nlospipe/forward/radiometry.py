"""Radiometry of the rig: how many photo-electrons per frame a hidden surface element yields.

Chain of the paper's Eqs. 1-4 with absolute units (``docs/simulator.md`` derives it):

1. The laser (average optical power ``P``, W) lights the wall spot ``l``; the spot is a
   Lambertian emitter of radiant intensity ``I(theta) = rho_w P cos(theta_l) / pi`` (W/sr).
2. A hidden element (area ``dA``, albedo ``rho``) at ``x`` receives
   ``E_x = I cos(theta_x,in) / |x - l|^2`` and has radiance ``L_x = rho E_x / pi``.
3. The wall point ``w`` seen by a pixel receives ``E_w = L_x dA cos(theta_x,out) cos(theta_w) / |x - w|^2``
   and has radiance ``L_w = rho_w E_w / pi``.
4. The pixel (pitch ``p``, lens f-number ``N``) collects ``Phi = L_w p^2 pi / (4 N^2) cos^4(alpha)``
   (camera equation; ``alpha`` is the ray's angle to the optical axis), so per frame of
   integration time ``t`` it yields ``e = QE Phi t lambda / (h c)`` electrons.

Together ``e = K rho dA G4 cos^4(alpha)``, with the four-cosine geometry factor
``G4 = cos_l cos_x,in cos_x,out cos_w / (|x - l|^2 |x - w|^2)`` (1/m^4) and the rig constant

    K = rho_w^2 P p^2 QE t lambda / (4 N^2 pi^2 h c)      [electrons m^2 per frame].

Ambient light of in-band irradiance ``E_a`` on the wall adds
``QE t lambda_a / (h c) * (rho_w E_a / pi) p^2 pi / (4 N^2) cos^4(alpha)`` electrons per frame,
unmodulated.
"""

from __future__ import annotations

import numpy as np

PLANCK_J_S = 6.62607015e-34
"""Planck constant (SI, exact)."""
C_LIGHT_M_PER_S = 299792458.0
"""Speed of light (SI, exact)."""


def _photoelectrons_per_joule(quantum_efficiency: float, wavelength_nm: float) -> float:
    return quantum_efficiency * wavelength_nm * 1e-9 / (PLANCK_J_S * C_LIGHT_M_PER_S)


def _etendue_factor(sensor) -> float:
    """``p^2 pi / (4 N^2)``: watts on a pixel per unit wall radiance (W / (W m^-2 sr^-1)) on axis."""
    pitch_m = sensor.pixel_pitch_um * 1e-6
    return pitch_m**2 * np.pi / (4.0 * sensor.f_number**2)


def signal_constant(rig) -> float:
    """``K`` of the module docstring: electrons per frame per (albedo x m^2 x m^-4), on axis."""
    s = rig.settings
    watts_per_radiance = _etendue_factor(s.sensor)
    electrons_per_j = _photoelectrons_per_joule(s.sensor.quantum_efficiency, s.laser.wavelength_nm)
    t_s = s.sensor.integration_time_ms * 1e-3
    # three Lambertian 1/pi (laser spot, hidden element, wall); the etendue factor brings back one pi
    return (s.wall.albedo**2 * s.laser.optical_power_w / np.pi**3) * watts_per_radiance * electrons_per_j * t_s


def ambient_electrons(rig) -> float:
    """Unmodulated ambient photo-electrons per frame on an on-axis pixel."""
    s = rig.settings
    radiance = s.wall.albedo * s.ambient.irradiance_w_m2 / np.pi
    electrons_per_j = _photoelectrons_per_joule(s.sensor.quantum_efficiency, s.ambient.wavelength_nm)
    return radiance * _etendue_factor(s.sensor) * electrons_per_j * s.sensor.integration_time_ms * 1e-3


def vignetting(rig) -> np.ndarray:
    """``cos^4(alpha)`` per pixel, shape (height, width): the camera's natural fall-off.

    Ones when ``camera.vignetting`` is false (a scanned sensor that sees each wall point on its
    axis, as in an imported capture).
    """
    from nlospipe.rig.geometry import camera_axes, pixel_rays

    cam = rig.settings.camera
    if not cam.vignetting:
        return np.ones((cam.height_px, cam.width_px))
    forward = camera_axes(rig)[2]
    return (pixel_rays(rig) @ forward) ** 4
