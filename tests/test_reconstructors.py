"""ZWFS reconstructors (loop.reconstructor): the pixel inversions, their use in the pipeline, the capture range."""
from __future__ import annotations

import numpy as np
import pytest

from rtc.reconstructors import PixelPhase, ReconstructorKind, ZwfsTerms, pixel_phase
from tools.assembly.build import build_bench, calibrate, make_pipeline, zwfs_terms
from tools.assembly.config import BenchConfig

THETA = np.pi / 2


def synthetic_terms(n: int = 200, seed: int = 0) -> ZwfsTerms:
    rng = np.random.default_rng(seed)
    clear = rng.uniform(0.8, 1.2, n)
    b = rng.uniform(0.4, 0.6, n)
    p = np.sqrt(clear)
    return ZwfsTerms(clear=clear, b2=b * b, pb=p * b, flux=1.7, theta=THETA)


def eq1(terms: ZwfsTerms, phi: np.ndarray) -> np.ndarray:
    """Paper Eq. 1 per pixel, in |P|^2 units."""
    t = terms.theta
    return terms.clear + 2 * terms.b2 * (1 - np.cos(t)) + 2 * terms.pb * (np.sin(phi) * np.sin(t)
                                                                          - np.cos(phi) * (1 - np.cos(t)))


def test_arcsin_inverts_eq1_over_its_whole_range():
    terms = synthetic_terms()
    phi = np.random.default_rng(1).uniform(-np.pi / 4 + 0.02, 3 * np.pi / 4 - 0.02, terms.clear.size)
    s = (eq1(terms, phi) / terms.flux).astype(np.float32)  # a frame normalised to unit mean, as the RTC has it
    got = PixelPhase(ReconstructorKind.arcsin, terms).apply(s)
    assert np.max(np.abs(got - phi)) < 2e-5


def test_second_order_inverts_the_quadratic_expansion_and_beats_linear_on_eq1():
    terms = synthetic_terms()
    t = terms.theta
    phi = np.random.default_rng(2).uniform(-0.5, 0.5, terms.clear.size)
    quad = (terms.clear + 2 * terms.b2 * (1 - np.cos(t))
            + 2 * terms.pb * (phi * np.sin(t) - (1 - phi**2 / 2) * (1 - np.cos(t))))
    rec = PixelPhase(ReconstructorKind.second_order, terms)
    assert np.max(np.abs(rec.apply((quad / terms.flux).astype(np.float32)) - phi)) < 2e-5
    # on the exact Eq. 1 it is off by the third order only, the linear inversion by the second
    exact = (eq1(terms, phi) / terms.flux).astype(np.float32)
    linear = (exact * terms.flux - eq1(terms, 0 * phi)) / (2 * terms.pb * np.sin(t))
    err_2 = np.sqrt(np.mean((rec.apply(exact) - phi) ** 2))
    err_1 = np.sqrt(np.mean((linear - phi) ** 2))
    assert err_2 < 0.25 * err_1


@pytest.mark.parametrize("kind", [ReconstructorKind.arcsin, ReconstructorKind.second_order])
def test_derivative_matches_finite_differences(kind):
    terms = synthetic_terms()
    rec = PixelPhase(kind, terms)
    s = (eq1(terms, np.full(terms.clear.size, 0.1)) / terms.flux)
    h = 1e-3
    fd = (rec.apply((s + h).astype(np.float32)).astype(np.float64)
          - rec.apply((s - h).astype(np.float32)).astype(np.float64)) / (2 * h)
    assert np.allclose(rec.derivative(s), fd, rtol=2e-3)


def test_linear_needs_no_terms_and_the_others_refuse_without_them():
    assert pixel_phase("linear", None) is None
    with pytest.raises(ValueError, match="needs the ZWFS model"):
        pixel_phase("arcsin", None)
    cfg = BenchConfig().with_changes(wfs={"sensor": "pwfs"}, calibration={"reference": "dm-flat"})
    assert zwfs_terms(cfg) is None


def test_the_model_terms_reproduce_the_zwfs_image_of_a_flat_wavefront():
    """Eq. 1 at phi = 0 with the model's terms is the sensor's own unaberrated image."""
    cfg = BenchConfig()
    terms = zwfs_terms(cfg)
    bench = build_bench(cfg)
    n = cfg.wfs.n_pix_prop
    image = bench.wfs.expected(np.zeros((n, n)))[bench.wfs.valid] / bench.wfs._e_per_unit
    assert np.allclose(eq1(terms, np.zeros(terms.clear.size)), image, rtol=1e-4, atol=1e-6)
    assert terms.flux == pytest.approx(image.mean(), rel=1e-9)


@pytest.fixture(scope="module")
def calibrated():
    cfg = BenchConfig()
    bench = build_bench(cfg)
    return cfg, bench, calibrate(cfg, bench)


def mode_estimate(cfg, bench, cal, kind: str, amplitude: float, mode: int) -> float:
    """A KL mode put on the DM at ``amplitude`` (commands), read back by a pipeline with ``kind``."""
    pipe = make_pipeline(cfg.with_changes(loop={"reconstructor": kind}), cal, bench.wfs.detector.bias_adu)
    det = bench.wfs.detector
    n = cfg.wfs.n_pix_prop

    def frame(commands):  # noiseless and not quantised (ADU as floats)
        phase = bench.path.wfs_phase(np.zeros((n, n)), bench.dm.surface_nm(commands))
        return bench.wfs.expected(phase) / det.gain_e_per_adu + det.bias_adu

    base = pipe.measure(frame(cal.flat)).copy()
    y = pipe.measure(frame(cal.flat + amplitude * cal.m2c[:, mode])) - base
    m = np.linalg.lstsq(cal.m2c[:, :pipe.n_modes], y, rcond=None)[0] / pipe.config.gain  # y has the gain in
    return float(m[mode])


def test_every_reconstructor_reads_a_small_mode_as_the_linear_one_does(calibrated):
    cfg, bench, cal = calibrated
    a = 0.5  # modal units are nm RMS of surface: 1 nm of OPD, deep in the linear range
    linear = mode_estimate(cfg, bench, cal, "linear", a, 5)
    assert linear == pytest.approx(a, rel=0.05)  # 1.04 a, measured: the calibration's noise
    for kind in ("arcsin", "second-order"):
        assert mode_estimate(cfg, bench, cal, kind, a, 5) == pytest.approx(linear, rel=0.01), kind


def test_the_nonlinear_reconstructors_read_a_large_mode_closer_to_the_truth(calibrated):
    """A low-order mode beyond the linear range (40 nm RMS of OPD): the linear estimate falls short most."""
    cfg, bench, cal = calibrated
    a = 20.0
    err = {k: abs(mode_estimate(cfg, bench, cal, k, a, 5) / a - 1) for k in ("linear", "arcsin", "second-order")}
    # measured: 0.13, 0.064, 0.106
    assert err["arcsin"] < 0.7 * err["linear"]
    assert err["second-order"] < err["linear"]


def test_a_reconstructor_is_a_live_setting(calibrated):
    cfg, bench, cal = calibrated
    pipe = make_pipeline(cfg, cal, bench.wfs.detector.bias_adu)
    assert pipe.config.reconstructor is ReconstructorKind.linear
    assert pipe.configure(reconstructor="arcsin").reconstructor is ReconstructorKind.arcsin
    frame = bench.wfs_frame(0.0, cal.flat, noise=False)
    assert np.all(np.isfinite(pipe.measure(frame)))
    with pytest.raises(ValueError):
        pipe.configure(reconstructor="cubic")


def test_capture_range_error_grows_with_the_residual():
    from tools.experiments.capture import capture_range
    curves = capture_range(BenchConfig(), reconstructors=("linear", "arcsin"), scales=(0.05, 0.5, 2.0),
                           n_frames=2, spacing=25)
    for c in curves:
        assert c.rms_nm[0] < c.rms_nm[1] < c.rms_nm[2]
        assert c.shape_error[0] < c.shape_error[2]  # the sensor's non-linearity
        assert c.shape_error[0] < 1.0  # a small residual is read, not noise
        assert c.capture_nm is None or c.rms_nm[0] < c.capture_nm <= c.rms_nm[2]
        assert c.us_per_frame > 0
