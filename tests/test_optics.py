"""Physical invariants of the optical models."""
from __future__ import annotations

import numpy as np
import pytest

from devices.dm import bmc492, bmc492_layout
from devices.optics import MFT, circular_pupil
from devices.pwfs import PyramidWFS
from devices.science import CoronagraphOptics, ScienceCamera
from devices.slm import SLMPlayer
from devices.zernike import random_static_aberration, zernike
from devices.zwfs import ZernikeWFS, ZwfsOptics, zwfs_intensity_eq1


def mid_frequency_phase(n: int, rms: float, seed: int = 0) -> np.ndarray:
    """Random phase with spatial frequencies 4..12 cycles/pupil, RMS ``rms`` rad on the pupil."""
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(n, 1 / n)
    fr = np.hypot(f[None, :], f[:, None])
    spec = (rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))) * ((fr >= 4) & (fr <= 12))
    ph = np.real(np.fft.ifft2(spec))
    pupil = circular_pupil(n) > 0
    return ph * rms / ph[pupil].std()


def test_pupil_has_1020_valid_pixels_on_36():
    # pi * 18^2 = 1017.9; pixel centres inside the disc: 1020
    assert circular_pupil(36).sum() == 1020


def test_mft_matches_fft_on_a_nyquist_grid():
    n = 32
    rng = np.random.default_rng(1)
    e = rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))
    # odd focal grid at 2 px per lambda/D: its centre pixel is the optical axis, like FFT bin 0
    mft = MFT(n, 2 * n - 1, (2 * n - 1) / 2, np.complex128)
    pad = np.zeros((2 * n, 2 * n), complex)
    pad[:n, :n] = e
    ref = np.abs(np.fft.fftshift(np.fft.fft2(pad)))[1:, 1:] / n**2
    assert np.allclose(np.abs(mft.forward(e)), ref, atol=1e-12)


def test_zwfs_matches_eq1_in_the_small_phase_regime():
    """Paper Eq. 1 with b from the unaberrated pupil, no field stop, phase 0.02 rad RMS."""
    wfs = ZernikeWFS(ZwfsOptics(field_stop_lod=None), complex64=False)
    phi = mid_frequency_phase(72, 0.02) * wfs.pupil
    b = wfs.diffracted_wave()
    m = wfs.pupil > 0
    model = wfs.intensity(phi) - wfs.intensity(0 * phi)
    eq1 = zwfs_intensity_eq1(wfs.pupil, b, phi, np.pi / 2) - zwfs_intensity_eq1(wfs.pupil, b, 0 * phi, np.pi / 2)
    err = np.sqrt(np.mean((model - eq1)[m] ** 2)) / np.sqrt(np.mean(eq1[m] ** 2))
    assert err < 0.01
    # Eq. 2 (zero aberration) holds exactly
    assert np.allclose(wfs.intensity(0 * phi)[m], zwfs_intensity_eq1(wfs.pupil, b, 0 * phi, np.pi / 2)[m])


def coverage(n: int, px_per_lod: float, diameter_lod: float, sub: int) -> np.ndarray:
    """Fraction of each pixel of an n x n grid centred between pixels covered by a disc."""
    u = (np.arange(n * sub) - (n * sub - 1) / 2) / (sub * px_per_lod)
    inside = np.hypot(u[None, :], u[:, None]) <= diameter_lod / 2
    return inside.reshape(n, sub, n, sub).mean(axis=(1, 3))


def brute_force_zwfs(phase: np.ndarray, pupil: np.ndarray, dot_lod: float, theta: float, fs_lod: float | None,
                     q: int = 16) -> np.ndarray:
    """Independent model: zero-pad by q, FFT, multiply by the (anti-aliased) focal mask, inverse FFT."""
    n = pupil.shape[0]
    big = n * q
    e = np.zeros((big, big), complex)
    e[:n, :n] = pupil * np.exp(1j * phase)
    f = np.fft.fftshift(np.fft.fft2(e))
    mask = 1 + (np.exp(1j * theta) - 1) * coverage(big, q, dot_lod, 4)
    if fs_lod is not None:
        mask = mask * coverage(big, q, fs_lod, 2)
    out = np.fft.ifft2(np.fft.ifftshift(f * mask))
    return np.abs(out[:n, :n]) ** 2


@pytest.mark.parametrize("fs_lod", [None, 35.0])
def test_zwfs_matches_brute_force_fft(fs_lod):
    wfs = ZernikeWFS(ZwfsOptics(field_stop_lod=fs_lod, n_pix_dot=32), complex64=False)
    phi = mid_frequency_phase(72, 0.3, seed=3) * wfs.pupil
    n = 72
    q = 16
    big = n * q
    # the masks are centred between focal pixels; FFT's zero frequency sits on pixel big/2,
    # so tilt the pupil by half a focal pixel to put the PSF on the mask centre
    x = np.arange(n)
    tilt = np.exp(-1j * np.pi * (x[None, :] + x[:, None]) / big)
    ref = brute_force_zwfs(np.angle(np.exp(1j * phi) * tilt) * (wfs.pupil > 0), wfs.pupil, 1.05, np.pi / 2, fs_lod,
                           q)
    model = wfs.intensity(phi)
    m = wfs.pupil > 0
    rel = np.sqrt(np.mean((model - ref)[m] ** 2)) / np.sqrt(np.mean(ref[m] ** 2))
    assert rel < 0.01


def test_fresh_dm_is_flat_and_influence_centroids_sit_on_actuators():
    dm = bmc492(72)
    assert dm.n_act == 492 and bmc492_layout().sum() == 492
    assert np.abs(dm.surface_nm(dm.flat)).max() < 1e-12
    inf = dm.influence_matrix().reshape(72, 72, -1)
    x = (np.arange(72) - 35.5) / 72
    central = np.flatnonzero(np.hypot(*dm.actuator_xy.T) < 0.3)
    for a in central[:20]:
        w = inf[:, :, a]
        cx, cy = (w.sum(0) * x).sum() / w.sum(), (w.sum(1) * x).sum() / w.sum()
        assert np.allclose((cx, cy), dm.actuator_xy[a], atol=1e-6)
    # 15 % coupling: the influence at the neighbour's position
    assert np.isclose(np.exp(np.log(dm.coupling)), 0.15)
    c = dm.flat.copy()
    c[central[0]] += 0.1
    assert np.isclose(dm.surface_nm(c).max(), 0.1 * 1500, rtol=0.02)


def test_dm_clips_commands_to_stroke():
    dm = bmc492(72)
    c = dm.flat.copy()
    c[:3] = [1.5, -0.2, np.float64(0.7)]
    clipped, n = dm.clip(c)
    assert n == 2 and clipped.min() >= 0 and clipped.max() <= 1
    same, n = dm.clip(dm.flat)
    assert n == 0 and np.array_equal(same, dm.flat)
    nan = dm.flat.copy()
    nan[5] = np.nan
    assert np.isnan(dm.clip(nan)[0][5])  # clipping does not hide a NaN (the driver rejects it before)


def test_pwfs_has_four_symmetric_pupils_and_responds_linearly_to_small_tilt():
    p = PyramidWFS()
    flat = p.expected(np.zeros((72, 72)))
    assert p.valid.sum() == 4 * 1020
    quads = [flat[:42, :42], flat[:42, 42:], flat[42:, :42], flat[42:, 42:]]
    sums = [q.sum() for q in quads]
    assert np.ptp(sums) / np.mean(sums) < 0.01
    x = (np.arange(72) - 35.5) / 72
    tilt = np.ones((72, 1)) * x[None, :] * 2 * np.pi  # 1 lambda/D peak-to-valley... scaled below
    d1 = p.expected(0.01 * tilt) - flat
    d2 = p.expected(0.02 * tilt) - flat
    assert np.linalg.norm(d2 - 2 * d1) / np.linalg.norm(2 * d1) < 0.05


def test_coronagraph_rejects_a_flat_wavefront_and_normalises_to_the_psf_peak():
    sci = ScienceCamera()
    im = sci.image(np.zeros((72, 72)))
    assert im.max() < 1e-2
    noncoro = ScienceCamera(CoronagraphOptics(coronagraph=False))
    assert np.isclose(noncoro.image(np.zeros((72, 72))).max(), 1.0)
    ab = 2 * np.pi / 770 * random_static_aberration(72, 20, 36, np.random.default_rng(0))
    assert sci.image(ab)[(sci.radius_lod > 3) & (sci.radius_lod < 6)].mean() > im[
        (sci.radius_lod > 3) & (sci.radius_lod < 6)].mean()


def test_science_exposure_integrates_over_steps():
    sci = ScienceCamera()
    a = 2 * np.pi / 770 * random_static_aberration(72, 30, 10, np.random.default_rng(1))
    sci.integrate(a)
    sci.integrate(-a)
    mean = sci.read_out()
    assert np.allclose(mean, (sci.image(a) + sci.image(-a)) / 2)
    with pytest.raises(RuntimeError):
        sci.read_out()


def test_slm_replays_at_its_own_rate():
    cube = np.arange(10, dtype=np.float32)[:, None, None] * np.ones((1, 4, 4), np.float32)
    slm = SLMPlayer(cube, rate_hz=350, response_time_s=0.0)
    assert slm.opd_nm(0.0)[0, 0] == 0
    assert slm.opd_nm(1 / 350)[0, 0] == 1
    assert slm.opd_nm(1 / 5000)[0, 0] == 0  # a 5 kHz loop sees the same screen 14 times
    assert slm.opd_nm(10 / 350)[0, 0] == 0  # wraps around
    slm.flat = True
    assert slm.opd_nm(3 / 350).max() == 0


def test_slm_liquid_crystal_response():
    """First-order relaxation: a held frame is shown exactly, an alternation is attenuated as predicted."""
    tau, rate = 1e-3, 350.0
    steady = SLMPlayer(np.full((8, 2, 2), 3.0, np.float32), rate, tau)
    assert np.allclose(steady.opd_nm(5 / rate, 1 / rate), 3.0)
    alt = np.array([(-1) ** k for k in range(40)], np.float32)[:, None, None] * np.ones((1, 2, 2), np.float32)
    slm = SLMPlayer(alt, rate, tau)
    period = 1 / rate
    beta = np.exp(-period / tau)
    a = tau / period * (1 - beta)  # weight of the starting state in a frame average
    c = -(1 - beta) / (1 + beta)  # starting state of an alternating steady state
    expected = (1 - a) + a * c
    shown = np.array([slm.opd_nm(k * period, period)[0, 0] for k in range(10, 14)])
    assert np.allclose(np.abs(shown), expected, rtol=1e-4)
    assert np.all(np.sign(shown) == alt[10:14, 0, 0])
    # a 5 kHz exposure inside one SLM frame sees part of the transition
    early = slm.opd_nm(10 * period, 1 / 5000)[0, 0]
    late = slm.opd_nm(10 * period + 12 / 5000, 1 / 5000)[0, 0]
    assert abs(late - 1) < abs(early - 1)


def test_slm_starts_from_the_flat_screen():
    """From t = 0 the SLM shows the same screens whatever the cube's length: no memory of its last frames."""
    rng = np.random.default_rng(3)
    cube = rng.normal(size=(40, 4, 4)).astype(np.float32)
    tau, period = 1e-3, 1 / 350.0
    long, short = SLMPlayer(cube, 350.0, tau), SLMPlayer(cube[:12], 350.0, tau)
    assert np.all(long.opd_nm(0.0) == 0)  # frame 0 is commanded at t = 0; the flat is still displayed
    a = tau / period * (1 - np.exp(-period / tau))  # weight of the starting state in a frame average
    assert np.allclose(long.opd_nm(0.0, period), (1 - a) * cube[0], rtol=1e-5)
    for k in range(8):
        t = k / 350.0
        assert np.array_equal(long.opd_nm(t, 1 / 350.0), short.opd_nm(t, 1 / 350.0))
    # once it has played, the memory is physical: after the wrap, frame 0 relaxes from the cube's last frame
    assert not np.allclose(short.opd_nm(12 / 350.0), cube[0])


def test_static_aberration_has_requested_rms():
    opd = random_static_aberration(72, 20.0, 36, np.random.default_rng(5))
    m = zernike(1, 72) != 0
    assert np.isclose(opd[m].std(), 20.0, rtol=1e-6)


def test_slm_resamples_the_cube_bilinearly_onto_the_propagation_grid():
    from devices.optics import bilinear_weights
    from devices.slm import SLMPlayer
    w = bilinear_weights(72, 108)
    assert np.allclose(w.sum(axis=1), 1.0)  # a constant stays constant
    x = np.arange(72) + 0.5
    u = (np.arange(108) + 0.5) * 72 / 108
    inner = (u > 0.5) & (u < 71.5)
    assert np.allclose((w @ x)[inner], u[inner])  # a ramp is reproduced exactly between the end pixels
    cube = np.random.default_rng(0).normal(size=(3, 72, 72)).astype(np.float32)
    fine = SLMPlayer(cube, 350.0, 1e-3, n_pix=108)
    same = SLMPlayer(cube, 350.0, 1e-3)
    t = 1.5 / 350
    # the liquid crystal's relaxation is linear: resampling after it is resampling each frame
    expected = (w @ same.opd_nm(t, 1 / 350).astype(np.float64) @ w.T)
    assert fine.opd_nm(t, 1 / 350).shape == (108, 108)
    assert np.allclose(fine.opd_nm(t, 1 / 350), expected, atol=1e-4)
    assert np.allclose(fine.commanded_nm(t), w @ cube[1].astype(np.float64) @ w.T, atol=1e-4)


@pytest.mark.parametrize("t_s, exposure_s", [(0.0, 1 / 350), (0.5, 1 / 350), (0.5, 1 / 1000), (0.5, 0.0),
                                              (0.1234, 1 / 5000), (0.01, 3 / 350), (10.0, 1 / 350)])
def test_slm_compiled_relaxation_is_the_numpy_one_bit_for_bit(t_s, exposure_s):
    # before the first frame, across the wrap, within a frame and over several
    cube = (30 * np.random.default_rng(1).normal(size=(50, 72, 72))).astype(np.float32)
    slm = SLMPlayer(cube, 350.0, 1e-3)
    assert np.array_equal(slm._relaxed(t_s, exposure_s), slm._relaxed_numpy(t_s, exposure_s))


def test_compiled_binning_and_digitisation_are_numpys():
    from devices.detector import Detector
    from devices.optics import bin_image, binned_intensity
    rng = np.random.default_rng(2)
    image = rng.random((108, 108))
    assert np.allclose(bin_image(image, 3), image.reshape(36, 3, 36, 3).sum(axis=(1, 3)), rtol=1e-14)
    field = (rng.normal(size=(108, 108)) + 1j * rng.normal(size=(108, 108))).astype(np.complex64)
    intensity = (field.real**2 + field.imag**2).astype(np.float64)
    assert np.allclose(binned_intensity(field, 3), intensity.reshape(36, 3, 36, 3).sum(axis=(1, 3)), rtol=1e-14)
    expected_e = 3000 * rng.random((36, 36)) - 200  # a few negative: clipped at 0
    for det in (Detector(), Detector(photon_noise=False), Detector(read_noise_e=0.0), Detector(bias_adu=0.0)):
        a, b = np.random.default_rng(7), np.random.default_rng(7)
        e = b.poisson(np.maximum(expected_e, 0.0)).astype(np.float64) if det.photon_noise else expected_e
        e = e + b.normal(0.0, det.read_noise_e, size=e.shape) if det.read_noise_e > 0 else e
        adu = np.clip(np.rint(e / det.gain_e_per_adu + det.bias_adu), 0, det.full_scale_adu).astype(np.uint16)
        assert np.array_equal(det.read_out(expected_e, a), adu)
        assert det.read_out(1e6 * np.ones((2, 2)), None).max() == det.full_scale_adu  # saturates


def test_an_mft_on_a_window_is_the_whole_mft_of_a_field_zero_outside_it():
    rng = np.random.default_rng(4)
    field = np.zeros((108, 108), np.complex64)
    field[9:99, 9:99] = rng.normal(size=(90, 90)) + 1j * rng.normal(size=(90, 90))
    whole, window = MFT(108, 129, 40.0, np.complex64), MFT(108, 129, 40.0, np.complex64, window=(9, 99))
    f = whole.forward(field)
    assert np.allclose(window.forward(field), f, atol=1e-5 * np.abs(f).max())
    back = window.backward(f)
    assert np.allclose(back, np.pad(whole.backward(f)[9:99, 9:99], 9), atol=1e-4 * np.abs(back).max())
    with pytest.raises(ValueError):
        MFT(108, 16, 3.0, window=(0, 109))


def test_dm_grid_rotation_and_pitch():
    from devices.config import DmConfig, make_dm
    c = np.random.default_rng(1).uniform(0.45, 0.55, 492)
    square, barely = make_dm(DmConfig(), 72), make_dm(DmConfig(rotation_deg=1e-9), 72)
    # the sparse (rotated) influence functions agree with the separable ones
    assert np.abs(square.surface_nm(c) - barely.surface_nm(c)).max() < 1e-3 * np.abs(square.surface_nm(c)).max()
    turned = make_dm(DmConfig(rotation_deg=5.0, edge_actuators=True, scale=0.98), 72)
    assert turned.pitch == pytest.approx(0.98 / 23)
    corner = np.argmax(np.hypot(*square.actuator_xy.T))
    angle = np.arctan2(*turned.actuator_xy[corner][::-1]) - np.arctan2(*square.actuator_xy[corner][::-1])
    assert np.rad2deg(angle) == pytest.approx(5.0, abs=1e-6)  # counter-clockwise
    assert np.allclose(turned.influence_matrix() @ (c - 0.5), turned.surface_nm(c).ravel(), rtol=1e-4, atol=1e-3)


def test_ncpa_power_law_tail_has_no_low_orders_and_scales_with_them():
    from devices.zernike import power_law_tail, zernike
    mask = zernike(1, 72) != 0
    t = power_law_tail(72, 20.0, 36, 3.0, np.random.default_rng(3))
    basis = np.stack([zernike(j, 72)[mask] for j in range(2, 38)], axis=1)
    coef = np.linalg.lstsq(basis, t[mask], rcond=None)[0]
    assert np.sqrt(np.mean((basis @ coef) ** 2)) < 1e-9 * np.sqrt(np.mean(t[mask] ** 2))
    assert np.all(t[~mask] == 0)
    t2 = power_law_tail(72, 40.0, 36, 3.0, np.random.default_rng(3))
    assert np.allclose(t2, 2 * t)
    steeper = power_law_tail(72, 20.0, 36, 4.0, np.random.default_rng(3))
    assert np.std(steeper[mask]) < np.std(t[mask])  # a steeper spectrum keeps less above the low orders


def test_the_ncpa_tail_can_have_its_own_rms_and_leaves_the_low_orders_alone():
    from devices.zernike import zernike
    from tools.assembly.build import optical_path
    from tools.assembly.config import BenchConfig

    def ncpa(**science):
        return optical_path(BenchConfig().with_changes(science=science)).ncpa_opd_nm

    low, tied = ncpa(ncpa_psd_slope=None), ncpa()
    mask = zernike(1, low.shape[0]) != 0
    tail_rms = lambda a: float(np.sqrt(np.mean((a - low)[mask] ** 2)))
    assert tail_rms(tied) > 1.0  # the default continues the low orders' spectrum
    sized = ncpa(ncpa_tail_rms_nm=5.0)
    assert tail_rms(sized) == pytest.approx(5.0, rel=1e-9)
    np.testing.assert_allclose(sized - low, (tied - low) * 5.0 / tail_rms(tied), atol=1e-9)  # the same pattern
    assert np.array_equal(ncpa(ncpa_psd_slope=None, ncpa_tail_rms_nm=5.0), low)  # no tail: nothing to size


def test_charge_diffusion_keeps_the_charge_and_blurs():
    from devices.detector import Detector
    img = np.zeros((36, 36))
    img[18, 18] = 1000.0
    d = Detector(diffusion_px=0.4)
    out = d.diffuse(img)
    assert out.sum() == pytest.approx(1000.0, rel=1e-9)
    assert out[18, 18] < 1000.0 and out[18, 19] > 0
    assert Detector().diffuse(img) is img
