"""Phase screens, frozen flow and the simulated first-stage XAO loop."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from devices.first_stage import FirstStage, FirstStageConfig
from devices.phase_screen import (
    Atmosphere,
    FrozenFlowLayer,
    fried_parameter_m,
    make_phase_screen,
    rad_to_nm,
    von_karman_structure_function,
)

PIXEL_M = 8.0 / 72
R0_M = fried_parameter_m(0.7)


def small_config(**overrides) -> FirstStageConfig:
    """A 20x20-actuator, 36-pixel first stage: same physics, built in a fraction of a second."""
    base = dict(n_pix=36, n_act=20, n_modes=200, screen_length_m=120.0)
    return FirstStageConfig(**(base | overrides))


def residual_rms_nm(stage: FirstStage, cube: np.ndarray) -> float:
    return float(np.sqrt(np.mean(cube[:, stage.pupil] ** 2)))


def test_fried_parameter_at_500nm():
    small_r = 0.01
    assert von_karman_structure_function(small_r, R0_M, 1e6)[0] == pytest.approx(
        6.88 * (small_r / R0_M) ** (5 / 3), rel=0.01
    )  # Kolmogorov limit of the theory
    assert R0_M == pytest.approx(0.98 * 500e-9 / (0.7 / 206264.806), rel=1e-8)
    assert R0_M == pytest.approx(0.1444, abs=1e-4)


@pytest.mark.parametrize("L0_m", [10.0, 25.0])
def test_structure_function_matches_von_karman(L0_m):
    """Six seeded 50 m screens (>= 2 L0 wide, no subharmonics): D(r) within 20 % from 0.2 to 8 m."""
    rng = np.random.default_rng(42)
    screens = [make_phase_screen((450, 450), PIXEL_M, R0_M, L0_m, rng) for _ in range(6)]
    phase = np.stack(screens) * (2 * np.pi / 500.0)  # rad at 500 nm
    for k in (2, 9, 27, 72):
        measured = 0.5 * (
            np.mean((phase[:, :, k:] - phase[:, :, :-k]) ** 2)
            + np.mean((phase[:, k:, :] - phase[:, :-k, :]) ** 2)
        )
        theory = von_karman_structure_function(k * PIXEL_M, R0_M, L0_m)[0]
        assert measured == pytest.approx(theory, rel=0.2), f"separation {k} px"


def make_layer(wind_ms: float, wind_dir_deg: float, seed: int = 0) -> FrozenFlowLayer:
    rng = np.random.default_rng(seed)
    screen = make_phase_screen((128, 256), PIXEL_M, R0_M, 25.0, rng)
    return FrozenFlowLayer(screen, PIXEL_M, 24, wind_ms, wind_dir_deg, rng)


@pytest.mark.parametrize("wind_dir_deg", [0.0, 90.0])
def test_frozen_flow_integer_shift_is_exact(wind_dir_deg):
    k = 3
    layer = make_layer(wind_ms=10.0, wind_dir_deg=wind_dir_deg)
    dt = k * PIXEL_M / 10.0
    for t in (0.0, 0.37, 2.0):  # t = 2 s crosses the strip's periodic wrap (256 px = 28 m)
        before, after = layer.opd_nm(t), layer.opd_nm(t + dt)
        if wind_dir_deg == 0.0:  # turbulence moves to +x (columns)
            np.testing.assert_allclose(after[:, k:], before[:, :-k], atol=1e-6)
        else:  # to +y (rows)
            np.testing.assert_allclose(after[k:, :], before[:-k, :], atol=1e-6)
        assert not np.allclose(after, before)


def test_frozen_flow_subpixel_shift_interpolates_smoothly():
    layer = make_layer(wind_ms=1.0, wind_dir_deg=0.0)
    step_s = 0.1 * PIXEL_M  # 0.1 pixel per call
    frames = [layer.opd_nm(i * step_s) for i in range(11)]
    steps = [np.std(b - a) for a, b in zip(frames, frames[1:])]
    assert max(steps) < 0.2 * np.std(frames[10] - frames[0])
    np.testing.assert_allclose(frames[10][:, 1:], frames[0][:, :-1], atol=1e-6)


def test_atmosphere_weights_layers_by_sqrt_fraction():
    a, b = make_layer(10.0, 0.0, seed=1), make_layer(20.0, 45.0, seed=2)
    atmosphere = Atmosphere([a, b], fractions=[1.0, 3.0])
    expected = 0.5 * a.opd_nm(0.01) + np.sqrt(0.75) * b.opd_nm(0.01)
    np.testing.assert_allclose(atmosphere.opd_nm(0.01), expected, atol=1e-9)


def test_rad_to_nm():
    assert rad_to_nm(2 * np.pi) == pytest.approx(500.0)


def test_run_shapes_dtype_and_pupil():
    stage = FirstStage(small_config(), np.random.default_rng(3))
    cube = stage.run(20)
    assert cube.shape == (20, 36, 36) and cube.dtype == np.float32
    assert np.all(cube[:, ~stage.pupil] == 0)
    np.testing.assert_allclose(cube[:, stage.pupil].mean(axis=1), 0, atol=1e-3)  # piston removed
    frame = next(stage.iter_frames())
    assert frame.shape == (36, 36) and frame.dtype == np.float32
    assert stage.sky_time_s == pytest.approx(0.1 + 21 / 2000)


def test_deterministic_for_a_seed_and_iter_matches_run():
    cube = FirstStage(small_config(), np.random.default_rng(7)).run(30)
    again = FirstStage(small_config(), np.random.default_rng(7))
    np.testing.assert_array_equal(np.stack(list(again.iter_frames(30))), cube)
    other = FirstStage(small_config(), np.random.default_rng(8)).run(30)
    assert not np.allclose(other, cube)


def test_command_delay_and_hold():
    """Wind 0, no warm-up: the DM stays flat for delay x 2 turbulence frames, then moves."""
    for delay in (1, 2):
        stage = FirstStage(small_config(wind_ms=0.0, warmup_s=0.0, delay_frames=delay), np.random.default_rng(1))
        cube = stage.run(2 * delay + 2)
        for i in range(1, 2 * delay):
            np.testing.assert_allclose(cube[i], cube[0], atol=1e-3)
        assert np.std(cube[2 * delay] - cube[0]) > 10.0
        np.testing.assert_allclose(cube[2 * delay + 1], cube[2 * delay], atol=1e-3)  # held 2 frames


def test_closed_loop_corrects_and_grows_with_wind():
    """Total residual << turbulence; its in-band (controlled-mode) part, the servo lag, grows ~ v."""
    rms, in_band = {}, {}
    for wind in (5.0, 30.0):
        stage = FirstStage(small_config(wind_ms=wind), np.random.default_rng(11))
        cube = stage.run(200)
        rms[wind] = residual_rms_nm(stage, cube)
        modal = cube[:, stage.pupil] @ stage.projector.T  # unit-RMS modes: sum of squares = variance
        in_band[wind] = float(np.sqrt(np.mean(np.sum(modal**2, axis=1))))
        t0 = stage.n_warmup_frames * stage.frame_period_s
        turbulence = np.std([stage.atmosphere.sample_nm(t0 + i / 2000) for i in range(0, 200, 20)], axis=1)
        assert rms[wind] < 0.15 * np.sqrt(np.mean(turbulence**2))
    assert in_band[30.0] > 3.0 * in_band[5.0]
    assert rms[30.0] > rms[5.0]


def test_a_fried_geometry_corrects_the_pupil_s_rim_as_its_inside():
    """OOPAO's DM geometry (n_act + 1 actuators across, the outer ones on the pupil's edge, valid out to
    D/2 + 0.7533 pitch) leaves as much residual on the pupil's outer ring as inside it; a grid whose outer
    actuators sit half a pitch inside the edge leaves the rim's turbulence largely uncorrected."""
    ratio = {}
    for geometry in ("inside", "fried"):
        stage = FirstStage(small_config(dm_geometry=geometry), np.random.default_rng(5))
        cube = stage.run(100)
        c = (np.arange(36) - 35 / 2) / 36
        r = np.hypot(c[:, None], c[None, :])
        ring, core = stage.pupil & (r >= 0.45), stage.pupil & (r < 0.4)
        ratio[geometry] = np.sqrt(np.mean(cube[:, ring] ** 2) / np.mean(cube[:, core] ** 2))
    assert ratio["fried"] < 1.2 and ratio["inside"] > 1.5, ratio


@pytest.mark.parametrize(
    ("field", "value"),
    [("wind_ms", -1.0), ("seeing_arcsec", 0.0), ("seeing_arcsec", -0.7), ("gain", 0.0)],
)
def test_bad_config_rejected_with_field_named(field, value):
    with pytest.raises(ValidationError, match=field):
        FirstStageConfig(**{field: value})


def test_config_is_frozen_and_rates_commensurate():
    config = FirstStageConfig()
    with pytest.raises(ValidationError):
        config.wind_ms = 20.0
    with pytest.raises(ValidationError, match="integer"):
        FirstStageConfig(turbulence_rate_hz=2000.0, loop_rate_hz=1500.0)


def test_nominal_first_stage_median_case():
    """The paper's 40x40 DM (OOPAO's 41 x 41 grid of a 40-sub-aperture system, the actuators valid out to
    D/2 + 0.7533 pitch) / 800 KL modes / 0.7" / 10 m/s: a residual of order 40-100 nm RMS on the 72-pixel
    grid (the paper's typical XAO: ~85 nm; the grid leaves out ~31 nm above 36 c/p)."""
    stage = FirstStage(FirstStageConfig(), np.random.default_rng(0))
    assert 1340 <= stage.dm.n_act <= 1370 and stage.kl.n_modes == 800
    cube = stage.run(200)
    assert cube.shape == (200, 72, 72)
    assert 40.0 < residual_rms_nm(stage, cube) < 100.0


def test_subaperture_sensor_aliases_high_orders_and_reads_its_own_modes_exactly():
    """A sub-aperture sensor (one per actuator) reads a controlled mode exactly, like the ideal one, but
    sees a 14 cycles/pupil ripple (beyond the DM's 10) as controlled modes, where the ideal one sees little."""
    from devices.first_stage import subaperture_averages

    ideal = FirstStage(small_config(), np.random.default_rng(0))
    sampled = FirstStage(small_config(wfs_subapertures=20), np.random.default_rng(0))
    mode = ideal.modes_nm[:, 5]
    for stage in (ideal, sampled):
        coefficients = stage.wfs_projector @ mode
        assert abs(coefficients[5] - 1.0) < 1e-3 and np.abs(np.delete(coefficients, 5)).max() < 1e-3
    n = ideal.pupil.shape[0]
    x = (np.arange(n) + 0.5) / n
    ripple = np.cos(2 * np.pi * 14 * x)[None, :].repeat(n, axis=0)[ideal.pupil]  # beyond the DM's band
    assert np.linalg.norm(sampled.wfs_projector @ ripple) > 3 * np.linalg.norm(ideal.wfs_projector @ ripple)  # 4.8 here
    weights = subaperture_averages(ideal.pupil, 20)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, rtol=1e-6)  # each row is a mean
