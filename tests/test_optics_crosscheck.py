"""Cross-checks of ghost's ZWFS and coronagraph optics against code written elsewhere.

- pyZELDA (N'Diaye, Vigan et al., the ZWFS paper authors' own code): its
  reference wave b, its analytical intensity (Eq. 1), its numerical
  propagation through the dot and its phase reconstruction (``Sensor.analyze``);
- HCIPy: ``ZernikeWavefrontSensorOptics`` (no field stop) and ``LyotCoronagraph``.

Like is compared with like: the same 72-pixel pupil array in the three codes
(pixel centres inside the disc, grid centred between pixels), a 1.05 lambda/D
dot with a pi/2 phase shift at 770 nm, no field stop (``field_stop_lod=None``:
neither pyZELDA nor HCIPy has one), phases in radians on the propagation grid.
Intensities are in units of the clear-pupil intensity |P|^2 = 1, as in pyZELDA.
The coronagraph is ghost's science arm (4 lambda/D opaque mask, 0.84 D Lyot stop,
3.22 px per lambda/D, 129 px image) normalised to the non-coronagraphic peak
with the Lyot stop in.

The tolerances are the measured agreement (2026-12-17, pyzelda 1.4, hcipy 0.7.1)
with some margin; each comment says what limits it. The docs (docs/model.md,
"Cross-checks against pyZELDA and HCIPy") quote the same numbers.
"""
from __future__ import annotations

import functools

import hcipy
import numpy as np
import pytest
from pyzelda import ztools
from pyzelda.zelda import Sensor

from devices.optics import circular_pupil
from devices.phase_screen import fried_parameter_m, make_phase_screen
from devices.science import CoronagraphOptics, ScienceCamera, annulus_contrast, radial_profile
from devices.zernike import zernike
from devices.zwfs import ZernikeWFS, ZwfsOptics

N = 72  # pixels across the pupil (ghost's n_pix_prop)
WAVE_M = 770e-9
PUPIL = circular_pupil(N)
IN = PUPIL > 0

# --- pyZELDA's conventions mapped to ghost's -------------------------------------------
# pyZELDA describes the mask physically: the diameter in lambda/D is d / (lambda F) and the
# phase shift is 2 pi (n - 1) z / lambda for a fused-silica step of depth z. Any F works.
PZ_FRATIO = 40.0
PZ_SUBSTRATE = "fused_silica"
PZ_DIAMETER_M = 1.05 * WAVE_M * PZ_FRATIO
PZ_DEPTH_M = WAVE_M / (4 * (ztools.refractive_index(WAVE_M, PZ_SUBSTRATE) - 1))  # pi/2 at 770 nm


# --- test phases (rad at 770 nm on the 72-pixel grid, zero outside the pupil) ----------
def zernike_phase(rms_rad: float, seed: int, j_max: int = 21) -> np.ndarray:
    """Random sum of Zernikes 2..j_max (coefficients ~ 1/n), scaled to ``rms_rad`` on the pupil."""
    rng = np.random.default_rng(seed)
    ph = np.zeros((N, N))
    for j in range(2, j_max + 1):
        n = int(np.ceil((np.sqrt(8 * j + 1) - 3) / 2))  # radial order of Noll index j
        ph += rng.normal() / n * zernike(j, N)
    ph[IN] -= ph[IN].mean()
    return ph * (rms_rad / ph[IN].std()) * PUPIL


def band_phase(rms_rad: float, seed: int, lo_cpp: float = 4.0, hi_cpp: float = 12.0) -> np.ndarray:
    """Filtered white noise with spatial frequencies lo..hi cycles per pupil, ``rms_rad`` on the pupil."""
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(N, 1 / N)
    fr = np.hypot(f[None, :], f[:, None])
    spec = (rng.normal(size=(N, N)) + 1j * rng.normal(size=(N, N))) * ((fr >= lo_cpp) & (fr <= hi_cpp))
    ph = np.real(np.fft.ifft2(spec))
    ph[IN] -= ph[IN].mean()
    return ph * (rms_rad / ph[IN].std()) * PUPIL


def turbulent_phase(rms_nm: float, seed: int, highpass_cpp: float | None = None) -> np.ndarray:
    """Von Karman OPD (8 m pupil, r0 at 0.7", L0 = 25 m) scaled to ``rms_nm``, as phase at 770 nm.

    With ``highpass_cpp`` the spatial frequencies below it are removed first: a first-stage
    residual dominated by the fitting error of a DM with that cut-off (20 c/p for 40x40).
    """
    pixel_m = 8.0 / N
    screen = make_phase_screen((512, 512), pixel_m, fried_parameter_m(0.7), 25.0, np.random.default_rng(seed))
    if highpass_cpp is not None:
        f = np.fft.fftfreq(512, pixel_m) * 8.0  # cycles per pupil
        keep = np.hypot(f[None, :], f[:, None]) > highpass_cpp
        screen = np.real(np.fft.ifft2(np.fft.fft2(screen) * keep))
    opd = screen[:N, :N].copy()
    opd[IN] -= opd[IN].mean()
    opd *= rms_nm / opd[IN].std()
    return 2 * np.pi * opd * 1e-9 / WAVE_M * PUPIL


@functools.cache
def phase(name: str) -> np.ndarray:
    return {
        "zernike-6nm": lambda: zernike_phase(0.05, seed=1),  # 0.05 rad: linear regime
        "zernike-61nm": lambda: zernike_phase(0.5, seed=2),  # 0.5 rad: moderate, non-linear
        "von-karman-30nm": lambda: turbulent_phase(30.0, seed=3),  # 0.24 rad
        "fitting-residual-80nm": lambda: turbulent_phase(80.0, seed=4, highpass_cpp=20.0),  # 0.65 rad
    }[name]()


PHASES = ["zernike-6nm", "zernike-61nm", "von-karman-30nm", "fitting-residual-80nm"]


# --- the codes under comparison ---------------------------------------------------------
@functools.cache
def ghost_zwfs(n_pix_dot: int = 16) -> ZernikeWFS:
    """ghost's ZWFS as the bench builds it, but without the field stop (16 px across the dot by default)."""
    return ZernikeWFS(ZwfsOptics(field_stop_lod=None, n_pix_dot=n_pix_dot))


def max_rel_diff(a: np.ndarray, ref: np.ndarray) -> float:
    """max |a - ref| / mean(ref) over the pupil."""
    return float(np.abs(a - ref)[IN].max() / ref[IN].mean())


def pyzelda_propagate(ph: np.ndarray) -> np.ndarray:
    """pyZELDA's numerical ZWFS propagation (MFT to a 300 px binary dot and back) of ``ph``."""
    return ztools.propagate_opd_map(ph * WAVE_M / (2 * np.pi), PZ_DIAMETER_M, PZ_DEPTH_M, PZ_SUBSTRATE,
                                    PZ_FRATIO, N, PUPIL, WAVE_M)


def _between_pixels(func):
    """``func`` with ``cpix=False`` forced: grids centred between pixels."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        kwargs["cpix"] = False
        return func(*args, **kwargs)
    return wrapper


@pytest.fixture()
def pyzelda_consistent_centring(monkeypatch):
    """Make pyZELDA 1.4's ``propagate_opd_map`` use one centring convention throughout.

    It transforms the pupil to the mask plane with ``mft(..., cpix=False)`` (grids centred
    between pixels, like ghost, HCIPy and pyZELDA's own ``create_reference_wave`` by default)
    but draws the mask disc and transforms back with ``cpix=True`` (centred on a pixel): the
    mask then sits 1/600 of its diameter off the PSF centre and the diffracted wave lands half
    a pupil pixel off the pupil, in both axes. With ``cpix=False`` for both it is the same
    propagation as ``create_reference_wave_beyond_pupil`` on the aberrated field.
    """
    monkeypatch.setattr(ztools.mft, "imft", _between_pixels(ztools.mft.imft))
    monkeypatch.setattr(ztools.aperture, "disc", _between_pixels(ztools.aperture.disc))


@functools.cache
def hcipy_zwfs() -> tuple[hcipy.Grid, hcipy.ZernikeWavefrontSensorOptics]:
    grid = hcipy.make_pupil_grid(N, 1.0)  # D = 1, wavelength = 1: lambda/D = 1
    # 256 px across a binary dot (HCIPy's default is 128)
    return grid, hcipy.ZernikeWavefrontSensorOptics(grid, phase_step=np.pi / 2, phase_dot_diameter=1.05,
                                                    num_pix=256)


def hcipy_zwfs_intensity(ph: np.ndarray) -> np.ndarray:
    grid, wfs = hcipy_zwfs()
    wf = hcipy.Wavefront(hcipy.Field((PUPIL * np.exp(1j * ph)).ravel(), grid), wavelength=1.0)
    return np.asarray(wfs.forward(wf).intensity).reshape(N, N)


# --- ZWFS vs pyZELDA ----------------------------------------------------------------------
def test_pupils_are_the_same_pixels_in_all_three_codes():
    grid, _ = hcipy_zwfs()
    assert np.array_equal(np.asarray(hcipy.make_circular_aperture(1.0)(grid)).reshape(N, N), PUPIL)
    # pyZELDA's create_reference_wave default (cpix=False) centres its grids between pixels, as ghost does
    assert np.array_equal(ztools.aperture.disc(N, N, diameter=True, cpix=False), PUPIL)
    assert int(PUPIL.sum()) == 4060


def test_diffracted_wave_matches_pyzelda_reference_wave():
    """b of Eq. 1 (the wave diffracted by the dot, flat wavefront) against pyZELDA's reference wave."""
    b_pz, expi = ztools.create_reference_wave(PZ_DIAMETER_M, PZ_DEPTH_M, PZ_SUBSTRATE, PZ_FRATIO, N, PUPIL,
                                              WAVE_M)
    assert abs(expi - 1j) < 1e-12  # the depth mapping gives pi/2
    assert np.abs(b_pz.imag).max() < 1e-12
    b = ghost_zwfs().diffracted_wave()
    # b spans 0.41 (edge) .. 0.57 (centre); measured max |delta b| 8.3e-4, set by ghost's
    # 16 px anti-aliased dot (a 1.06 lambda/D dot moves it to 8.5e-3)
    assert np.abs(b - b_pz.real)[IN].max() < 1.5e-3


# max |I_ghost - I_ref| / <I> in the pupil for ghost's default 16 px dot, against pyZELDA (consistent
# centring) and HCIPy, measured 2026-12-17 (the two numbers below, in that order). ghost with a 64 px dot:
# <= 4.6e-4 against both. pyZELDA and HCIPy agree with each other to 3e-5 .. 2.3e-4 on the same phases.
ZWFS_TOL = {
    "zernike-6nm": 2e-3,  # measured 1.0e-3, 1.0e-3
    "zernike-61nm": 6e-3,  # measured 4.3e-3, 4.2e-3
    "von-karman-30nm": 3e-3,  # measured 2.1e-3, 1.9e-3
    "fitting-residual-80nm": 6e-3,  # measured 3.9e-3, 3.8e-3
}
# what a wrong convention costs against HCIPy (measured on the same phases): a 1.06 lambda/D dot 5.0e-3 ..
# 3.9e-2, a 2 % error on the phase shift 2.6e-2 .. 4.5e-2, the opposite phase sign 0.5 .. 2.7


@pytest.mark.parametrize("name", PHASES)
def test_zwfs_intensity_matches_pyzelda_propagation(name, pyzelda_consistent_centring):
    ph = phase(name)
    ref = pyzelda_propagate(ph)
    # the residual is ghost's dot sampling (16 px, anti-aliased, across 1.155 lambda/D): with 64 px it
    # drops ~10x, to the level of pyZELDA's own discretisation (a binary dot 300 px across)
    assert max_rel_diff(ghost_zwfs().intensity(ph), ref) < ZWFS_TOL[name]
    assert max_rel_diff(ghost_zwfs(64).intensity(ph), ref) < 1e-3
    # the two references agree with each other better still (measured 3e-5 .. 2.3e-4)
    assert max_rel_diff(hcipy_zwfs_intensity(ph), ref) < 5e-4


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "pyZELDA 1.4 propagate_opd_map mixes centring conventions (mft cpix=False, mask disc and imft "
    "cpix=True): its mask sits 1/600 of its diameter off the PSF and its diffracted wave half a pixel "
    "off the pupil; measured max|dI|/<I> 3.2e-3 .. 3.2e-2 against ghost and 4.1e-3 .. 2.8e-2 against "
    "HCIPy (2026-12-17). An XPASS means pyZELDA fixed it: drop pyzelda_consistent_centring."))
@pytest.mark.parametrize("name", PHASES)
def test_pyzelda_shipped_propagation_is_off_centre(name):
    ph = phase(name)
    assert max_rel_diff(ghost_zwfs().intensity(ph), pyzelda_propagate(ph)) < ZWFS_TOL[name]


@pytest.mark.parametrize("rms_rad", [0.02, 0.05])
def test_zwfs_follows_pyzelda_eq1_in_the_linear_regime(rms_rad):
    """pyZELDA's analytical intensity (paper Eq. 1, its own b) against ghost's propagation.

    Eq. 1 takes b from the unaberrated pupil, so it holds for phases whose spectrum lies outside
    the dot: here 4..12 cycles per pupil. (On low-order Zernikes it is ~12 % off in the signal
    I - I_0 already at 0.02 rad, for pyZELDA's own propagation as much as for ghost's, which
    agree to 1e-3: the dot then diffracts part of the aberration too.)
    """
    ph = band_phase(rms_rad, seed=5)
    b_pz = ztools.create_reference_wave(PZ_DIAMETER_M, PZ_DEPTH_M, PZ_SUBSTRATE, PZ_FRATIO, N, PUPIL,
                                        WAVE_M)[0].real[IN]
    eq1, _, _ = ztools.zelda_analytical_intensity(ph[IN], b=b_pz, theta=np.pi / 2)
    eq1_flat, _, _ = ztools.zelda_analytical_intensity(0 * ph[IN], b=b_pz, theta=np.pi / 2)
    wfs = ghost_zwfs()
    signal = (wfs.intensity(ph) - wfs.intensity(0 * ph))[IN]
    signal_eq1 = eq1 - eq1_flat
    err = np.sqrt(np.mean((signal - signal_eq1) ** 2) / np.mean(signal_eq1**2))
    # measured 5.1e-3 (0.02 rad) and 5.9e-3 (0.05 rad): what remains of the phase's leakage into the dot;
    # a 1.06 lambda/D dot gives 1.2e-2, the opposite phase sign 2.0
    assert err < 1e-2
    # and the flat-wavefront image is Eq. 2 of the paper with pyZELDA's b: measured 3.0e-4 (ghost's dot
    # sampling); a 1.06 lambda/D dot gives 2.6e-3, a 2 % error on the phase shift 1.6e-2
    assert np.abs(wfs.intensity(0 * ph)[IN] - eq1_flat).max() < 1e-3


@pytest.mark.parametrize("rms_rad", [0.02, 0.05])
def test_pyzelda_reconstructs_the_phase_from_ghost_zwfs_images(rms_rad):
    """pyZELDA's ``Sensor.analyze`` (second-order inversion of Eq. 1) on ghost's images gives the input phase."""
    sensor = Sensor("CLASSIC", mask_Fratio=PZ_FRATIO, mask_diameter=PZ_DIAMETER_M, mask_depth=PZ_DEPTH_M,
                    mask_substrate=PZ_SUBSTRATE, pupil_diameter=N, pupil_telescope=True,
                    pupil_function=lambda n: circular_pupil(n), silent=True)
    assert np.array_equal(sensor.pupil, PUPIL)
    ph = band_phase(rms_rad, seed=6)
    wfs = ghost_zwfs()
    clear = np.abs(wfs.field(0 * ph, dot=False)) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):  # analyze divides by the clear pupil everywhere
        opd_nm = sensor.analyze(clear, wfs.intensity(ph), WAVE_M)
    truth_nm = ph * WAVE_M * 1e9 / (2 * np.pi)
    err = (opd_nm - truth_nm)[IN]
    # measured 0.82 % (0.02 rad) and 0.66 % (0.05 rad) RMS of the input: the same Eq. 1 limit as above.
    # The opposite phase sign gives 200 %, a 1.06 lambda/D dot 5.3 % and 2.1 %, a 2 % error on the phase
    # shift 6.8 % and 2.7 %.
    assert err.std() / truth_nm[IN].std() < 1.5e-2


# --- ZWFS vs HCIPy --------------------------------------------------------------------------
@pytest.mark.parametrize("name", PHASES)
def test_zwfs_intensity_matches_hcipy_zernike_wfs(name):
    ph = phase(name)
    ref = hcipy_zwfs_intensity(ph)
    assert max_rel_diff(ghost_zwfs().intensity(ph), ref) < ZWFS_TOL[name]
    # with 64 px across ghost's dot: measured 7e-5 .. 2.7e-4 (HCIPy's binary 256 px dot)
    assert max_rel_diff(ghost_zwfs(64).intensity(ph), ref) < 1e-3


# --- Lyot coronagraph vs HCIPy --------------------------------------------------------------
@functools.cache
def hcipy_lyot() -> tuple:
    """HCIPy's LyotCoronagraph with ghost's science-arm geometry, and its normalising peak."""
    sci = CoronagraphOptics()
    grid = hcipy.make_pupil_grid(N, 1.0)
    pupil = hcipy.Field(PUPIL.ravel(), grid)
    lyot = hcipy.make_circular_aperture(sci.lyot_stop_fraction)(grid)
    # the opaque mask on a grid just covering it, 256 px across, 8x supersampled edge
    fpm_grid = hcipy.make_uniform_grid([256, 256], sci.fpm_diameter_lod)
    fpm = 1 - hcipy.evaluate_supersampled(hcipy.make_circular_aperture(sci.fpm_diameter_lod), fpm_grid, 8)
    coro = hcipy.LyotCoronagraph(grid, fpm, lyot)
    image_grid = hcipy.make_uniform_grid([sci.n_pix_image] * 2, sci.n_pix_image / sci.px_per_lod)
    camera = hcipy.FraunhoferPropagator(grid, image_grid)
    peak = camera.forward(hcipy.Wavefront(pupil * lyot)).intensity.max()
    return grid, pupil, lyot, coro, camera, peak


def hcipy_coronagraphic_image(ph: np.ndarray) -> np.ndarray:
    grid, pupil, _, coro, camera, peak = hcipy_lyot()
    wf = hcipy.Wavefront(pupil * np.exp(1j * hcipy.Field(ph.ravel(), grid)))
    n = CoronagraphOptics().n_pix_image
    return np.asarray(camera.forward(coro.forward(wf)).intensity / peak).reshape(n, n)


LYOT_CASES = {
    "flat": lambda: np.zeros((N, N)),
    "ncpa-20nm": lambda: zernike_phase(2 * np.pi * 20 / 770, seed=7, j_max=36),
    "von-karman-30nm": lambda: phase("von-karman-30nm"),
    "fitting-residual-80nm": lambda: phase("fitting-residual-80nm"),
}


def test_lyot_geometry_is_the_same_in_hcipy():
    grid, _, lyot, *_ = hcipy_lyot()
    cam = ScienceCamera()
    assert np.array_equal(np.asarray(lyot).reshape(N, N), cam.lyot)
    n = CoronagraphOptics().n_pix_image
    x = np.asarray(hcipy.make_uniform_grid([n] * 2, n / CoronagraphOptics().px_per_lod).x).reshape(n, n)
    assert np.allclose(np.hypot(x, x.T), cam.radius_lod)


@pytest.mark.parametrize("case", list(LYOT_CASES))
def test_coronagraphic_image_matches_hcipy_lyot_coronagraph(case):
    ph = LYOT_CASES[case]() * PUPIL
    ref = hcipy_coronagraphic_image(ph)
    cam = ScienceCamera()
    img = cam.image(ph)
    r = cam.radius_lod
    # contrast in 1 lambda/D annuli at 5 and 10 lambda/D, relative: measured <= 3.0e-3 and <= 6.3e-3 (flat;
    # 0.75 .. 2.3e-3 and 0.4 .. 4.7e-3 aberrated). The flat wavefront leaves 2.0e-5 at 5 and 2.6e-6 at 10
    # lambda/D in both codes. A 4.1 lambda/D mask moves the flat contrast at 5 lambda/D by 2.5e-2, a
    # 0.83 D Lyot stop by -0.15.
    for r_lod, tol in ((5.0, 5e-3), (10.0, 1e-2)):
        c, c_ref = annulus_contrast(img, r, r_lod)[0], annulus_contrast(ref, r, r_lod)[0]
        assert abs(c / c_ref - 1) < tol, (r_lod, c, c_ref)
    # the azimuthal profile (0.5 lambda/D bins) from 3 to 18 lambda/D, relative: measured 5.8e-3 .. 1.2e-2
    _, prof = radial_profile(img, r)
    centres, prof_ref = radial_profile(ref, r)
    sel = (centres > 3) & (centres < 18)
    assert np.abs(prof / prof_ref - 1)[sel].max() < 1.5e-2
    # the whole image there, pixel by pixel (orientation, speckle positions), RMS relative: measured
    # 3.0e-3 .. 8.9e-3; the opposite phase sign (image rotated by 180 deg) gives 0.75 .. 1.1
    zone = (r > 3) & (r < 18)
    assert np.sqrt(np.mean((img - ref)[zone] ** 2) / np.mean(ref[zone] ** 2)) < 1.2e-2
    # the residual is ghost's sampling of the 4 lambda/D mask (32 px across 4.4 lambda/D, anti-aliased):
    # with 128 px it drops ~20x (measured 1.4e-4 .. 4.3e-4)
    fine = ScienceCamera(CoronagraphOptics(n_pix_fpm=128)).image(ph)
    assert np.sqrt(np.mean((fine - ref)[zone] ** 2) / np.mean(ref[zone] ** 2)) < 1e-3
