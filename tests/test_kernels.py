"""The compiled frame paths (rtc/kernels.py, devices/linear_camera.py) against the arithmetic they replace."""
from __future__ import annotations

import numpy as np
import pytest

from rtc import kernels
from rtc.config import LoopConfig
from rtc.controllers import AveragingIntegrator
from rtc.pipeline import Pipeline


def bench_like(n_valid=200, n_act=60, n_modes=40, bias=100.0, matrix="float32", leak=0.95, gain=0.6, cls=Pipeline,
               rate_hz=350.0):
    """A pipeline of realistic shape and scale: a 16x16 frame, ``n_valid`` valid pixels, random IM."""
    rng = np.random.default_rng(3)
    valid = np.zeros(256, bool)
    valid[rng.choice(256, n_valid, replace=False)] = True
    im = rng.normal(size=(n_valid, n_modes))
    m2c = rng.normal(size=(n_act, n_modes)) * 0.02
    ref = 1.0 + 0.05 * rng.normal(size=n_valid)
    cfg = LoopConfig(gain=gain, leak=leak, n_modes=n_modes, matrix=matrix, rate_hz=rate_hz)
    return cls(valid.reshape(16, 16), ref, im, m2c, np.full(n_act, 0.5), cfg, bias_adu=bias), valid, ref


def frames(valid, ref, bias, n, rng, dtype=np.uint16, flux=800.0, spread=0.2):
    out = []
    for _ in range(n):
        f = np.full(256, bias, np.float64)
        f[valid] += flux * (ref + spread * rng.normal(size=ref.size))
        out.append(np.rint(f).astype(dtype).reshape(16, 16) if dtype == np.uint16 else f.astype(dtype).reshape(16, 16))
    return out


def numpy_step(pipe: Pipeline, frame: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The frame path as the numpy code computed it: y, the new offset and commands, clipped count."""
    m = pipe._control
    v = frame.ravel()[pipe._index].astype(np.float64) - float(pipe.bias)
    s = v * (v.size / v.sum())
    y = m.cm_act.astype(np.float64) @ s - m.cm_act.astype(np.float64) @ pipe.reference.astype(np.float64)
    u = float(m.leak) * u - y
    c = pipe.flat + u
    return y, u, int(np.count_nonzero((c < 0) | (c > 1)))


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_compiled_frame_path_is_the_numpy_arithmetic(dtype):
    """Frame by frame for 40 closed-loop frames, raw uint16 and float32 frames: y, u and the commands."""
    pipe, valid, ref = bench_like()
    rng = np.random.default_rng(5)
    pipe.close()
    u = np.zeros(pipe.flat.size)
    for f in frames(valid, ref, 100.0, 40, rng, dtype):
        y_ref, u, _ = numpy_step(pipe, f, u)
        commands = pipe.react(f)
        np.testing.assert_allclose(pipe._y, y_ref, rtol=2e-4, atol=2e-6 * np.abs(y_ref).max())
        np.testing.assert_allclose(pipe.offset, u, rtol=2e-4, atol=2e-5 * np.abs(u).max())
        np.testing.assert_allclose(commands, np.clip(pipe.flat + pipe.offset, 0, 1), rtol=0, atol=0)


def test_clipping_is_counted_and_commands_stay_in_the_stroke():
    pipe, valid, ref = bench_like(leak=1.0, gain=2.0)
    rng = np.random.default_rng(6)
    pipe.close()
    u = np.zeros(pipe.flat.size)
    seen = 0
    for f in frames(valid, ref, 100.0, 60, rng, spread=2.0):
        _, u, n = numpy_step(pipe, f, u)
        c = pipe.react(f)
        assert pipe._n_clipped == n and 0.0 <= c.min() and c.max() <= 1.0
        seen = max(seen, n)
    assert seen > 0  # the case was exercised


def test_open_loop_measures_without_touching_the_dm():
    pipe, valid, ref = bench_like()
    f = frames(valid, ref, 100.0, 1, np.random.default_rng(7))[0]
    c = pipe.react(f)
    assert not pipe.closed and np.all(c == pipe.flat) and np.all(pipe.offset == 0) and np.abs(pipe._y).max() > 0


def test_returned_commands_survive_the_next_frame():
    """The kernel writes into two buffers in turn: the commands a caller holds do not change under it."""
    pipe, valid, ref = bench_like()
    pipe.close()
    fs = frames(valid, ref, 100.0, 3, np.random.default_rng(8))
    first = pipe.react(fs[0])
    kept = first.copy()
    second = pipe.react(fs[1])
    assert second is not first and np.array_equal(first, kept)


def test_a_frame_without_flux_changes_nothing_and_is_reported():
    pipe, valid, ref = bench_like()
    pipe.close()
    f = frames(valid, ref, 100.0, 1, np.random.default_rng(9))[0]
    before = pipe.react(f).copy()
    dark = np.full((16, 16), 100, np.uint16)  # the bias alone
    r = pipe.step(dark)
    assert r.event and "without flux" in r.event and np.array_equal(r.commands, before)
    assert np.array_equal(pipe.commands, before)


def test_a_law_of_its_own_still_runs_through_measure_and_integrate():
    """``integrate`` overridden (AveragingIntegrator): not the fused kernel, and the same measurement."""
    avg, valid, ref = bench_like(cls=AveragingIntegrator)
    base, _, _ = bench_like()
    assert not avg._own_law and base._own_law
    f = frames(valid, ref, 100.0, 1, np.random.default_rng(10))[0]
    avg.close(), base.close()
    avg.react(f), base.react(f)
    np.testing.assert_allclose(avg._y, base._y, rtol=1e-5, atol=1e-8)


def test_int8_storage_error_is_the_quantisation_bound():
    """Per-row int8: each row's error at most half a step (max|row| / 254) per element; y follows."""
    rng = np.random.default_rng(11)
    m = rng.normal(size=(37, 301)).astype(np.float32)
    q, scale = kernels.quantise_rows(m)
    err = np.abs(q * scale[:, None] - m)
    assert np.all(err <= 0.5 * scale[:, None] * (1 + 1e-6))
    v = rng.normal(size=301).astype(np.float32)
    y = np.empty(37, np.float32)
    kernels.mvm_int8(q, scale, v, y)
    np.testing.assert_allclose(y, (q.astype(np.float64) * scale[:, None]) @ v, rtol=1e-4, atol=1e-4)
    # through the pipeline: y within the bound that the quantisation error gives
    p32, valid, ref = bench_like()
    p8, _, _ = bench_like(matrix="int8")
    f = frames(valid, ref, 100.0, 1, np.random.default_rng(12))[0]
    p32.react(f), p8.react(f)
    s = f.ravel()[p32._index].astype(np.float64) - 100.0
    bound = 0.5 * np.abs(p8._control.scale[:, None] * np.ones_like(s)).sum(axis=1) * (s.size / s.sum()) * np.abs(s).max()
    assert np.all(np.abs(p8._y - p32._y) <= bound)
    assert np.abs(p8._y - p32._y).max() < 0.02 * np.abs(p32._y).max()


def test_matrix_storage_auto_is_float32_up_to_350_hz_and_int8_above():
    """``loop.matrix = auto`` (the default) stores the command matrix as float32 at loop rates up to the
    paper's 350 Hz and as int8 rows above; an explicit choice holds at every rate."""
    assert LoopConfig().matrix is kernels.MatrixStorage.auto
    for rate, stored in ((100.0, np.float32), (350.0, np.float32), (351.0, np.int8), (1000.0, np.int8), (5000.0, np.int8)):
        assert LoopConfig(rate_hz=rate).storage is kernels.MatrixStorage(np.dtype(stored).name)
        pipe, _, _ = bench_like(matrix="auto", rate_hz=rate)
        assert pipe._control.matrix.dtype == stored
        assert (pipe._control.scale is None) == (stored is np.float32)
    for rate in (350.0, 5000.0):
        assert LoopConfig(rate_hz=rate, matrix="float32").storage is kernels.MatrixStorage.float32
        assert LoopConfig(rate_hz=rate, matrix="int8").storage is kernels.MatrixStorage.int8


def test_bare_reference_kernel_is_a_leaky_integrator():
    rng = np.random.default_rng(13)
    m = rng.normal(size=(20, 50)).astype(np.float32)
    v = rng.normal(size=50).astype(np.float32)
    u = rng.normal(size=20).astype(np.float32)
    u0, y = u.copy(), np.empty(20, np.float32)
    kernels.bare_leaky_integrator(v, m, u, y, 0.9)
    np.testing.assert_allclose(u, 0.9 * u0 - m @ v, rtol=1e-5, atol=1e-5)


def test_linear_camera_kernel_noise_has_the_poisson_and_read_variance():
    """The compiled linear camera: the mean is the first-order image, the variance E + read noise^2."""
    from devices.linear_camera import NORMAL_BLOCK, LinearisedCamera, LinearReference

    class Camera:  # the WavefrontSensorCamera surface the linear camera uses
        def __init__(self):
            from devices.detector import Detector
            self.detector = Detector(read_noise_e=3.0, gain_e_per_adu=1.0, bias_adu=100.0)
            self.valid = np.zeros((8, 8), bool)
            self.valid[2:6, 2:6] = True
            self.frame_shape = (8, 8)

    cam = Camera()
    rng = np.random.default_rng(14)
    im = rng.normal(size=(16, 5)).astype(np.float32) * 0.1
    lin = LinearisedCamera(cam, im, gaussian_noise=True)
    e0 = np.full((8, 8), 400.0)
    c0 = np.full(5, 0.5, np.float32)
    ref = LinearReference(e0, c0, np.float32(400.0))
    c = c0 + np.float32(0.3)
    expected = lin.expected(ref, c)
    stack = np.array([lin.expose(ref, c, rng).astype(np.float64) - 100.0 for _ in range(4000)])
    n = stack.shape[0]
    assert np.abs(stack.mean(0) - expected).max() < 5 * np.sqrt((expected.max() + 9.0) / n)
    var = stack.var(0)
    assert np.abs(var / (expected + 9.0 + 1 / 12) - 1).max() < 0.15  # + the ADC's 1/12
    # the normals are drawn NORMAL_BLOCK frames at a time: the very stream of one frame's worth per frame
    # (and a block is of the generator it was drawn from: another one starts a new block)
    one_by_one = LinearisedCamera(cam, im, gaussian_noise=True, normal_block=1)
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    for _ in range(NORMAL_BLOCK + 3):
        assert np.array_equal(lin.expose(ref, c, rng_a), one_by_one.expose(ref, c, rng_b))


def test_the_dm_apply_clips_counts_and_maps_in_one_pass():
    from devices.dm import DeformableMirror, apply_to_grid, bmc492_layout

    dm = DeformableMirror(bmc492_layout(), n_pix=48)
    commands = np.random.default_rng(3).uniform(-0.2, 1.2, dm.n_act).astype(np.float32)
    commands[7] = np.nan
    grid = np.full(dm.layout.size, -1.0, np.float32)
    applied = np.empty(dm.n_act, np.float32)
    n = apply_to_grid(commands, np.flatnonzero(dm.layout), applied, grid)
    expected = np.clip(np.nan_to_num(commands, nan=0.0), 0.0, 1.0)
    assert np.array_equal(applied, expected)
    assert n == int(np.count_nonzero((commands < 0) | (commands > 1))) + 1  # the NaN too
    assert np.array_equal(grid.reshape(dm.layout.shape), np.where(dm.layout, dm.to_grid(expected), -1.0))
