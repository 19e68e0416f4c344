"""Transient rendering and radiometry against cases with known answers (one tiny patch, hand formulas)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nlospipe.forward.radiometry import ambient_electrons, signal_constant, vignetting
from nlospipe.rig.config import rig_from_dict
from nlospipe.scenes.surfaces import SurfaceSamples
from nlospipe.simulator.render import FineBins, RenderGeometry, render

C_M_PER_NS = 299792458.0 * 1e-9

# A hand-made layout (metres): laser, its spot on the wall z = 0, camera, two wall samples.
L0 = np.array([1.1, 0.0, 2.0])
SPOT = np.array([-0.7, 0.0, 0.0])
CAMERA = np.array([1.0, 0.0, 2.0])
WALL_N = np.array([0.0, 0.0, 1.0])
WALLS = np.array([[0.3, -0.2, 0.0], [-0.1, 0.25, 0.0]])
GAIN = np.array([0.93, 0.71])                    # per-pixel cos^4 vignetting stand-ins
PATCH_X = np.array([-0.45, 0.1, 1.8])
PATCH_NORMAL = np.array([0.15, -0.1, -1.0]) / np.linalg.norm([0.15, -0.1, -1.0])   # faces the wall, tilted
AREAS = np.array([2e-5, 3e-5, 1e-5, 4e-5])       # total 1e-4 m^2, all at the same point
ALBEDOS = np.array([0.9, 0.5, 0.7, 0.2])
K = 1.7e5                                        # electrons m^2 per frame (the small rig: 1.68e5)
BINS = FineBins(start_ns=22.44, step_ns=0.33, count=199, oversample=10)


def geometry(walls=WALLS, gain=GAIN):
    return RenderGeometry(walls, np.broadcast_to(WALL_N, walls.shape).copy(), gain, L0, SPOT, WALL_N, CAMERA)


def patch(normal=PATCH_NORMAL, point=PATCH_X):
    n = len(AREAS)
    return SurfaceSamples(np.tile(point, (n, 1)), np.tile(normal, (n, 1)), AREAS.copy(), ALBEDOS.copy())


def hand_electrons_and_time(w, gain, point=PATCH_X, normal=PATCH_NORMAL):
    """e = K sum(rho dA) cos_l cos_in cos_out cos_w / (r1^2 r2^2) * gain and tau of Eq. 9, written out."""
    to_x = point - SPOT
    r1 = math.sqrt(to_x @ to_x)
    cos_l = (to_x @ WALL_N) / r1                 # leaving the laser spot
    cos_in = (-to_x @ normal) / r1               # arriving at the patch
    to_w = w - point
    r2 = math.sqrt(to_w @ to_w)
    cos_out = (to_w @ normal) / r2               # leaving the patch
    cos_w = (-to_w @ WALL_N) / r2                # arriving at the wall sample
    electrons = K * float(ALBEDOS @ AREAS) * cos_l * cos_in * cos_out * cos_w / (r1**2 * r2**2) * gain
    path = np.linalg.norm(L0 - SPOT) + r1 + r2 + np.linalg.norm(w - CAMERA)
    return electrons, path / C_M_PER_NS


def fine_deposition(geom, samples, bins=BINS):
    """The fine (sub-bin) transient of every pixel: render with an identity 'correlation' so that
    ``difference = fine @ I`` returns the fine deposition itself."""
    transient, fine, total = render(geom, samples, K, bins, np.eye(bins.fine_count))
    return transient, fine, total


def test_single_patch_total_electrons_match_the_hand_formula():
    transient, fine, total = fine_deposition(geometry(), patch())
    for n in range(len(WALLS)):
        electrons, _ = hand_electrons_and_time(WALLS[n], GAIN[n])
        assert electrons > 0
        assert total[n] == pytest.approx(electrons, rel=1e-9)
        assert fine[n].sum() == pytest.approx(electrons, rel=1e-9)


def test_single_patch_gives_one_peak_at_the_analytic_time():
    transient, fine, total = fine_deposition(geometry(), patch())
    centres = BINS.fine_centres_ns()
    for n in range(len(WALLS)):
        _, tau = hand_electrons_and_time(WALLS[n], GAIN[n])
        assert BINS.start_ns < tau < BINS.start_ns + BINS.count * BINS.step_ns
        nonzero = np.flatnonzero(fine[n])
        # linear splat: at most the two sub-bins around tau, adjacent, bracketing it
        assert 1 <= len(nonzero) <= 2 and np.ptp(nonzero) <= 1
        assert centres[nonzero[0]] <= tau + 1e-9 and (len(nonzero) == 1 or centres[nonzero[-1]] >= tau)
        centroid = (fine[n] * centres).sum() / fine[n].sum()
        assert abs(centroid - tau) < 0.01 * BINS.step_ns
        # the rig-bin transient: one or two adjacent bins, the peak within one bin of tau
        bins_nz = np.flatnonzero(transient[n])
        assert 1 <= len(bins_nz) <= 2 and np.ptp(bins_nz) <= 1
        peak_time = BINS.start_ns + BINS.step_ns * transient[n].argmax()
        assert abs(peak_time - tau) <= BINS.step_ns
        # inside the window, the binned transient holds every electron
        assert transient[n].sum() == pytest.approx(total[n], rel=1e-12)


def test_the_two_pixels_differ_by_their_geometry_not_just_the_gain():
    _, _, total = render(geometry(), patch(), K, BINS)
    _, _, flat = render(geometry(gain=np.ones(2)), patch(), K, BINS)
    np.testing.assert_allclose(total, flat * GAIN, rtol=1e-12)          # gain is a pure factor
    e0, _ = hand_electrons_and_time(WALLS[0], 1.0)
    e1, _ = hand_electrons_and_time(WALLS[1], 1.0)
    assert flat[0] / flat[1] == pytest.approx(e0 / e1, rel=1e-9) and abs(e0 / e1 - 1) > 0.01


def test_inverse_square_falloff_along_the_laser_ray():
    """Moving the patch along the spot-to-patch ray (normal fixed) only scales |x - l|^2 and the second leg."""
    near = SPOT + 0.5 * (PATCH_X - SPOT)
    _, _, total_near = render(geometry(), patch(point=near), K, BINS)
    e_near, _ = hand_electrons_and_time(WALLS[0], GAIN[0], point=near)
    assert total_near[0] == pytest.approx(e_near, rel=1e-9)
    # a factor of 4 from r1 alone; r2 and the cosines at w change too, which the hand formula includes
    _, _, total_far = render(geometry(), patch(), K, BINS)
    e_far, _ = hand_electrons_and_time(WALLS[0], GAIN[0])
    assert total_near[0] / total_far[0] == pytest.approx(e_near / e_far, rel=1e-9)


def test_patch_facing_away_from_the_wall_gives_zero():
    transient, difference, total = render(geometry(), patch(normal=-PATCH_NORMAL), K, BINS,
                                          np.ones((3, BINS.fine_count)))
    assert np.all(transient == 0) and np.all(difference == 0) and np.all(total == 0)


def test_patch_behind_the_laser_spots_plane_gives_zero():
    behind = PATCH_X * np.array([1, 1, -1])      # z < 0: on the far side of the wall
    transient, _, total = render(geometry(), patch(point=behind, normal=np.array([0.0, 0.0, 1.0])), K, BINS)
    assert np.all(transient == 0) and np.all(total == 0)


def test_arrival_outside_the_window_counts_in_total_but_not_in_the_transient():
    _, tau = hand_electrons_and_time(WALLS[0], GAIN[0])
    late = FineBins(start_ns=tau + 5.0, step_ns=0.33, count=20, oversample=10)
    transient, _, total = render(geometry(), patch(), K, late)
    assert total[0] > 0
    assert np.all(transient == 0)


def test_difference_is_the_correlation_weighted_fine_deposition():
    """D_m = sum_j c_m(t_j) e_j: a 'correlation' that is a ramp in time gives sum_j t_j e_j = tau * e."""
    centres = BINS.fine_centres_ns()
    ramp = np.stack([centres, np.ones_like(centres)])
    _, difference, total = render(geometry(), patch(), K, BINS, ramp)
    for n in range(len(WALLS)):
        electrons, tau = hand_electrons_and_time(WALLS[n], GAIN[n])
        assert difference[n, 1] == pytest.approx(electrons, rel=1e-9)
        assert difference[n, 0] == pytest.approx(tau * electrons, rel=1e-9)   # linear splat keeps the first moment


def test_many_patches_add_linearly():
    samples = patch()
    other = patch(point=PATCH_X + np.array([0.2, -0.1, 0.3]))
    both = SurfaceSamples.concatenate([samples, other])
    t_a, _, e_a = render(geometry(), samples, K, BINS)
    t_b, _, e_b = render(geometry(), other, K, BINS)
    t_ab, _, e_ab = render(geometry(), both, K, BINS, workers=1)
    np.testing.assert_allclose(t_ab, t_a + t_b, rtol=1e-12, atol=0)
    np.testing.assert_allclose(e_ab, e_a + e_b, rtol=1e-12)


def test_no_samples_gives_zeros():
    transient, difference, total = render(geometry(), SurfaceSamples.concatenate([]), K, BINS, np.ones((2, 1990)))
    assert transient.shape == (2, 199) and difference.shape == (2, 2)
    assert not transient.any() and not difference.any() and not total.any()


# --- radiometry ---------------------------------------------------------------------------------

H_PLANCK = 6.62607015e-34
C_SI = 299792458.0


def test_signal_constant_of_the_paper_rig_matches_the_docstring_formula(paper_rig):
    """K = rho_w^2 P p^2 QE t lambda / (4 N^2 pi^2 h c), with the paper rig's numbers typed in by hand."""
    rho_w, power, pitch, qe, t, lam, n = 0.8, 0.75, 45e-6, 0.3, 10e-3, 650e-9, 1.2
    expected = rho_w**2 * power * pitch**2 * qe * t * lam / (4 * n**2 * math.pi**2 * H_PLANCK * C_SI)
    assert signal_constant(paper_rig) == pytest.approx(expected, rel=1e-12)
    assert 1.6e5 < expected < 1.7e5              # ~1.68e5 electrons m^2 per frame


def test_signal_constant_equals_the_step_by_step_radiometric_chain(paper_rig):
    """Steps 1-4 of the radiometry docstring for rho = 1, dA = 1 m^2, all cosines 1 and both legs 1 m."""
    s = paper_rig.settings
    intensity_w_sr = s.wall.albedo * s.laser.optical_power_w / math.pi          # Lambertian laser spot
    radiance_x = 1.0 * intensity_w_sr / 1.0**2 / math.pi                        # hidden element, rho = 1
    radiance_w = s.wall.albedo * (radiance_x * 1.0 / 1.0**2) / math.pi          # wall point
    pitch = s.sensor.pixel_pitch_um * 1e-6
    watts = radiance_w * pitch**2 * math.pi / (4 * s.sensor.f_number**2)         # camera equation, on axis
    photon_j = H_PLANCK * C_SI / (s.laser.wavelength_nm * 1e-9)
    electrons = watts * s.sensor.integration_time_ms * 1e-3 / photon_j * s.sensor.quantum_efficiency
    assert signal_constant(paper_rig) == pytest.approx(electrons, rel=1e-12)


def test_signal_constant_scales_with_power_and_albedo_squared(paper_rig):
    plain = paper_rig.to_dict()
    plain["laser"]["optical_power_w"] *= 2
    plain["wall"]["albedo"] = 0.4
    changed = rig_from_dict(plain, paper_rig.base_dir)
    assert signal_constant(changed) == pytest.approx(signal_constant(paper_rig) * 2 / 4, rel=1e-12)


def test_ambient_electrons_of_the_paper_rig_match_the_docstring_formula(paper_rig):
    """QE t lambda_a / (h c) * (rho_w E_a / pi) * p^2 pi / (4 N^2)."""
    qe, t, lam_a, rho_w, e_a, pitch, n = 0.3, 10e-3, 600e-9, 0.8, 0.01, 45e-6, 1.2
    expected = qe * t * lam_a / (H_PLANCK * C_SI) * (rho_w * e_a / math.pi) * pitch**2 * math.pi / (4 * n**2)
    assert ambient_electrons(paper_rig) == pytest.approx(expected, rel=1e-12)


def test_vignetting_is_cos4_of_the_angle_to_the_axis(small_rig):
    plain = small_rig.to_dict()
    plain["camera"].update(position=[0.0, 0.0, 2.0], look_at=[0.0, 0.0, 0.0], width_px=21, height_px=15,
                           fov_deg=30.0)
    rig = rig_from_dict(plain, small_rig.base_dir)
    v = vignetting(rig)
    assert v[7, 10] == pytest.approx(1.0, abs=1e-15)
    # corner pixel centre: tan(alpha)^2 = (u^2 + v^2) / f^2 with u = 10, v = 7 px and f = 10.5 / tan(15 deg)
    f = 10.5 / math.tan(math.radians(15.0))
    cos2 = 1.0 / (1.0 + (10.0**2 + 7.0**2) / f**2)
    assert v[0, 0] == pytest.approx(cos2**2, rel=1e-12)
    np.testing.assert_allclose(v, v[::-1, ::-1], rtol=1e-12)        # symmetric about the centre
