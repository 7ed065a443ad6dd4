"""Physics of the ZWFS loop found by the loop-opening investigation (README, "Why some loops open").

- the ZWFS-flat reference is the clear pupil: a camera pixel on the pupil edge is only
  partly lit, and "flat intensity" is relative to that illumination;
- inside the DM's band the calibrated ZWFS loop is unbiased: on a frozen residual it
  converges on the least-squares DM fit (sign, units, registration, calibration);
- light from spatial frequencies beyond the DM's reach that passes the field stop is read
  as DM modes, more so through a larger stop (the paper's aliasing, App. A.3);
- the command-RMS safety limit is far above what the DM needs to fit the hardest
  first-stage residual of the paper, so a loop that reaches it has truly diverged.
"""
from __future__ import annotations

import numpy as np
import pytest

from calibration.reference import normalised
from devices.dm import bmc492
from devices.first_stage import FirstStage, FirstStageConfig
from devices.optics import bin_image, circular_pupil
from devices.zwfs import ZernikeWFS, ZwfsOptics
from rtc.config import SafetyConfig
from rtc.pipeline import command_matrix

N_MODES = 350


def band_limited_opd(n: int, f_lo: float, f_hi: float, rms_nm: float, seed: int) -> np.ndarray:
    """Random OPD (nm) on the n-pixel pupil with a Kolmogorov-like f^-11/3 spectrum in [f_lo, f_hi] cycles/pupil."""
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(n, 1 / n)
    fr = np.hypot(f[None, :], f[:, None])
    band = (fr >= f_lo) & (fr <= f_hi)
    amp = np.zeros_like(fr)
    amp[band] = fr[band] ** (-11 / 6)
    opd = np.real(np.fft.ifft2((rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))) * amp))
    pupil = circular_pupil(n) > 0
    opd = (opd - opd[pupil].mean()) * pupil
    return opd * rms_nm / opd[pupil].std()


def modal_measurement(bench, cal, opd_nm: np.ndarray, commands: np.ndarray) -> np.ndarray:
    """Noiseless modal measurement (CM of the first N_MODES modes) for an extra OPD in front of the DM."""
    k = 2 * np.pi / bench.wavelength_nm
    opd = opd_nm + bench.common_opd_nm - 2.0 * bench.dm.surface_nm(commands)
    signal = normalised(bench.wfs.expected(k * opd)[bench.wfs.valid]) - cal.reference
    return command_matrix(cal.modal_im, N_MODES) @ signal


def dm_fit_commands(bench, cal, opd_nm: np.ndarray) -> np.ndarray:
    """DM command offset whose reflected OPD (2 x surface) best fits ``opd_nm`` on the controlled modes."""
    pupil = circular_pupil(bench.dm.n_pix) > 0
    m2c = cal.m2c[:, :N_MODES]
    modes = bench.dm.influence_matrix(pupil) @ m2c  # nm of surface per modal unit
    return m2c @ np.linalg.lstsq(modes, opd_nm[pupil] / 2.0, rcond=None)[0]


def test_zwfs_flat_reference_is_the_clear_pupil_image(default_config, static_bench):
    from tools.assembly.build import reference_signal

    wfs = ZernikeWFS(ZwfsOptics(field_stop_lod=None), complex64=False)
    lit = bin_image(wfs.pupil, wfs.bin) / wfs.bin**2  # geometric fraction of each camera pixel inside the pupil
    clear = wfs.clear_pupil_image()
    assert np.allclose(clear / clear.max(), lit, atol=1e-6)
    edge = lit[wfs.valid] < 1
    assert 40 <= edge.sum() <= 50  # 44 of the 1020 valid pixels are half or three-quarter lit
    # with the nominal 35 lambda/D stop the clear pupil also rings near the edge; the reference keeps it
    ref = reference_signal(default_config, static_bench.wfs)
    assert np.allclose(ref, normalised(static_bench.wfs.clear_pupil_image()[static_bench.wfs.valid]))
    assert ref[edge].mean() < 0.8 * ref[~edge].mean()


def test_two_step_null_reaches_the_reference_on_the_pupil_edge(static_bench, calibration):
    k = 2 * np.pi / static_bench.wavelength_nm
    wfs = static_bench.wfs
    opd = static_bench.common_opd_nm - 2.0 * static_bench.dm.surface_nm(calibration.flat)
    s = normalised(wfs.expected(k * opd)[wfs.valid]) - calibration.reference
    edge = (bin_image(wfs.pupil, wfs.bin) / wfs.bin**2)[wfs.valid] < 1
    # against a uniform target the edge pixels stayed ~0.34 below it; the clear pupil is reachable
    assert np.sqrt(np.mean(s[edge] ** 2)) < 0.2
    assert np.sqrt(np.mean(s[~edge] ** 2)) < 0.05


@pytest.mark.parametrize("rms_nm", [20.0, 40.0])
def test_loop_on_a_frozen_in_band_residual_converges_on_the_dm_fit(static_bench, calibration, rms_nm):
    """Up to the paper's linear range (0.05 lambda = 38 nm RMS) the ZWFS loop finds the right DM shape."""
    m2c = calibration.m2c[:, :N_MODES]

    def converge(opd: np.ndarray) -> np.ndarray:
        x = np.zeros(N_MODES)
        for _ in range(60):
            x -= 0.6 * modal_measurement(static_bench, calibration, opd, calibration.flat + m2c @ x)
        return m2c @ x

    opd = band_limited_opd(static_bench.dm.n_pix, 1.0, 10.0, rms_nm, seed=4)
    target = dm_fit_commands(static_bench, calibration, opd)
    reached = converge(opd) - converge(0 * opd)  # relative to the loop's own null on the static bench
    assert np.linalg.norm(reached - target) < 0.05 * np.linalg.norm(target)


def test_frequencies_beyond_the_dm_alias_into_its_modes_through_a_larger_field_stop(default_config):
    """OPD at 19-24 cycles/pupil (beyond the DM's square band, 12 cycles on axis, 17 on the diagonal).

    Its linear signal is blocked by the 35 lambda/D stop (radius 17.5) and passes the 49 lambda/D one,
    where the 36-pixel camera (Nyquist 18) folds it onto the DM's modes. Its second-order signal (the
    cos phi term of Eq. 1: difference frequencies of the OPD with itself) lands at low spatial
    frequencies and passes either stop.
    """
    from tools.assembly.build import build_bench, calibrate

    n = default_config.wfs.n_pix_prop
    opd = band_limited_opd(n, 19.0, 24.0, 40.0, seed=5)
    eps = 0.05
    linear, even = {}, {}
    for stop in (35.0, 49.0):
        cfg = default_config.with_changes(wfs={"field_stop_lod": stop})
        bench = build_bench(cfg, np.zeros((2, n, n), np.float32))
        cal = calibrate(cfg, bench)
        w = np.sqrt(np.mean(cal.m2c[:, :N_MODES] ** 2, axis=0))  # command RMS per modal unit

        def read(x: np.ndarray) -> np.ndarray:
            return modal_measurement(bench, cal, x, cal.flat)

        lin = (read(eps * opd) - read(-eps * opd)) / (2 * eps)
        sec = (read(opd) + read(-opd)) / 2 - read(0 * opd)
        linear[stop] = float(np.sqrt(np.sum((lin * w) ** 2)))
        even[stop] = float(np.sqrt(np.sum((sec * w) ** 2)))
    assert linear[49.0] > 3 * linear[35.0]
    # through 49 lambda/D, 40 nm there reads as a DM residual of a few 1e-3 (median OL telemetry: 7.4e-3)
    assert linear[49.0] > 1.5e-3
    # the second-order part does not care about the stop
    assert 0.5 < even[49.0] / even[35.0] < 2.0
    assert even[35.0] > 5e-4


@pytest.mark.parametrize("turbulence", [{"seeing_arcsec": 1.0}, {"wind_ms": 34.0}])
def test_safety_limit_is_far_above_the_command_that_fits_the_hardest_residuals(turbulence):
    """The DM's best fit of the 1.0" and 34 m/s first-stage residuals needs < 1/3 of the command-RMS limit."""
    config = FirstStageConfig(**turbulence, warmup_s=0.05)
    cube = FirstStage(config, np.random.default_rng(3)).run(30).astype(np.float64)
    n = config.n_pix
    dm = bmc492(n)
    from calibration.kl import make_kl_basis
    from devices.config import valid_actuators

    pupil = circular_pupil(n) > 0
    valid = valid_actuators(dm, pupil)
    influence = dm.influence_matrix(pupil)[:, valid]
    kl = make_kl_basis(influence, pupil, config.diameter_m / n, config.r0_m, config.L0_m, n_modes=N_MODES)
    modes = influence @ kl.m2c
    coeffs = np.linalg.lstsq(modes, (cube[:, pupil] / 2.0).T, rcond=None)[0]  # surface = OPD / 2
    command_rms = np.sqrt(np.mean((kl.m2c @ coeffs) ** 2, axis=0))
    assert command_rms.max() < SafetyConfig().max_command_rms / 3
    assert command_rms.min() > 0.002  # and the fit is not trivially zero
