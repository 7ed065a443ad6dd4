"""Calibration: Hadamard vs zonal IM, KL basis, command matrix, two-step calibration, FITS files."""
from __future__ import annotations

import numpy as np
import pytest

from calibration.fits import CalibrationFileError, load_calibration, save_calibration
from calibration.interaction import hadamard_im, hadamard_patterns, zonal_im
from calibration.kl import make_kl_basis
from devices.config import valid_actuators
from devices.dm import DeformableMirror, bmc492_layout
from devices.optics import circular_pupil
from rtc.pipeline import command_matrix
from tools.assembly.build import bench_measure, dm_kl_m2c


def test_hadamard_patterns_are_orthogonal():
    p = hadamard_patterns(492)
    assert p.shape == (512, 492)
    assert np.allclose(p.T @ p, 512 * np.eye(492))


def test_hadamard_im_equals_zonal_push_pull_im():
    """On a linear(ised) sensor both methods give the same zonal IM."""
    # a small DM and a noiseless ZWFS keep this fast; the ZWFS is quadratic, push-pull cancels even terms
    from devices.zwfs import ZernikeWFS, ZwfsOptics

    layout = bmc492_layout(8, corner=2)
    dm = DeformableMirror(layout, 36, coupling=0.15)
    wfs = ZernikeWFS(ZwfsOptics(field_stop_lod=None, n_pix_prop=36, n_pix_cam=36), complex64=False)
    k = 2 * np.pi / 770

    def measure(c):
        return wfs.expected(-2 * k * dm.surface_nm(c))[wfs.valid]

    had = hadamard_im(measure, dm.flat, 1e-4)
    zon = zonal_im(measure, dm.flat, 1e-4)
    assert np.linalg.norm(had - zon) / np.linalg.norm(zon) < 1e-3


def test_kl_modes_are_orthonormal_zero_mean_and_sorted(default_config):
    m2c = dm_kl_m2c(default_config)
    n = default_config.wfs.n_pix_prop  # the grid the basis is computed on
    dm = DeformableMirror(bmc492_layout(), n)
    pupil = circular_pupil(n) > 0
    modes = dm.influence_matrix(pupil) @ m2c
    gram = modes.T @ modes / pupil.sum()
    assert np.abs(gram - np.eye(m2c.shape[1])).max() < 1e-8
    assert np.abs(modes.mean(axis=0)).max() < 1e-8
    valid = valid_actuators(dm, pupil)
    assert m2c.shape[1] == valid.sum() - 1
    assert np.all(m2c[~valid] == 0)


def test_the_kl_basis_over_all_492_actuators_moves_the_ones_outside_the_pupil(default_config):
    """``dm.controlled = "all"``: 491 modes, every actuator in some of them, still orthonormal on the pupil."""
    cfg = default_config.with_changes(dm={"controlled": "all"}, wfs={"n_pix_prop": 72})  # a coarser grid: faster
    m2c = dm_kl_m2c(cfg)
    n = cfg.wfs.n_pix_prop
    dm = DeformableMirror(bmc492_layout(), n)
    pupil = circular_pupil(n) > 0
    outside = ~valid_actuators(dm, pupil)
    assert m2c.shape == (492, 491) and outside.sum() == 44
    assert np.abs(m2c[outside, :350]).max() > 0.1 * np.abs(m2c[~outside, :350]).max()
    modes = dm.influence_matrix(pupil) @ m2c[:, :350]
    assert np.abs(modes.T @ modes / pupil.sum() - np.eye(350)).max() < 1e-8


def test_kl_variance_decreases():
    dm = DeformableMirror(bmc492_layout(12, corner=3), 36)
    pupil = circular_pupil(36) > 0
    inf = dm.influence_matrix(pupil)
    kl = make_kl_basis(inf, pupil, 8 / 36, 0.14, 25.0)
    assert np.all(np.diff(kl.variance) <= 1e-12 * kl.variance[0])
    with pytest.raises(ValueError, match="n_modes"):
        make_kl_basis(inf, pupil, 8 / 36, n_modes=dm.n_act)


def test_command_matrix_inverts_the_im_on_controlled_modes(calibration):
    cm = command_matrix(calibration.modal_im, 350)
    prod = cm @ calibration.modal_im[:, :350]
    assert np.abs(prod - np.eye(350)).max() < 1e-6
    with pytest.raises(ValueError, match="n_modes"):
        command_matrix(calibration.modal_im, 10_000)


def test_two_step_calibration_nulls_the_static_signal(default_config, static_bench, calibration):
    meta = calibration.meta
    assert calibration.flat.shape == (492,)
    # the first closed loop on the static bench removed most of the bench aberration's signal
    from tools.assembly.build import reference_signal

    measure = bench_measure(static_bench, np.random.default_rng(0))
    static_bench.slm.flat = True
    s_bias = measure(static_bench.dm.flat) - reference_signal(default_config, static_bench.wfs)
    s_flat = measure(calibration.flat) - reference_signal(default_config, static_bench.wfs)
    static_bench.slm.flat = False
    cm = command_matrix(calibration.modal_im, 350)
    assert np.linalg.norm(cm @ s_flat) < 0.2 * np.linalg.norm(cm @ s_bias)
    assert meta["sensor"] == "zwfs"


def test_calibration_fits_round_trip_and_clear_errors(tmp_path, calibration):
    path = save_calibration(tmp_path / "cal.fits", calibration)
    back = load_calibration(path)
    for name in ("valid", "reference", "zonal_im", "m2c", "modal_im", "flat"):
        assert np.array_equal(getattr(back, name), getattr(calibration, name)), name
    assert back.meta["reference"] == "zwfs-flat"
    with pytest.raises(CalibrationFileError, match="not found"):
        load_calibration(tmp_path / "missing.fits")
    bad = tmp_path / "corrupt.fits"
    bad.write_bytes(b"SIMPLE  = garbage" + bytes(100))
    with pytest.raises(CalibrationFileError, match="corrupt.fits"):
        load_calibration(bad)


def test_a_calibration_does_not_depend_on_the_callers_blas_threads(default_config, calibration):
    """Two BLAS threads once gave another calibration under the same cache key (the Poisson draws follow
    the expected images, whose last bits depend on the summation order): generation runs one thread."""
    from tools.assembly.blas import blas_threads
    from tools.assembly.build import calibrate
    with blas_threads(2):  # the suite runs one thread (conftest), as ``calibration`` was made
        two = calibrate(default_config, use_cache=False)
    assert np.array_equal(two.zonal_im, calibration.zonal_im) and np.array_equal(two.flat, calibration.flat)
