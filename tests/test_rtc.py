"""RTC pipeline: signal, integrator, modes while running, clipping, divergence, bad input."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from rtc.config import LoopConfig, SafetyConfig
from rtc.controllers import AveragingIntegrator
from rtc.pipeline import Pipeline


def toy_pipeline(gain=0.5, leak=1.0, n_modes=3, safety=SafetyConfig(), bias=0.0):
    """Identity-like sensor: 3 modes seen by 6 pixels, 4 actuators."""
    rng = np.random.default_rng(0)
    valid = np.ones((2, 3), bool)
    im = rng.normal(size=(6, 3))
    m2c = rng.normal(size=(4, 3)) * 0.01
    cfg = LoopConfig(gain=gain, leak=leak, n_modes=n_modes, safety=safety)
    return Pipeline(valid, np.ones(6), im, m2c, np.full(4, 0.5), cfg, bias_adu=bias), im, m2c


def frame_for(signal):
    """A frame whose normalised signal (unit mean) minus the unit reference equals a zero-mean ``signal``."""
    return (1.0 + signal).reshape(2, 3).astype(np.float32)


def test_integrator_step_response():
    """A constant modal error e gives x_k = -g e (1 - (leak)^k)/(1 - leak) in open-loop integration."""
    pipe, im, m2c = toy_pipeline(gain=0.5, leak=0.9)
    pipe.close()
    # a frame whose signal is constant: m = CM s
    s = np.array([0.1, -0.1, 0.05, -0.05, 0.02, -0.02])
    m = np.linalg.pinv(im) @ s
    xs = []
    for _ in range(30):
        r = pipe.step(frame_for(s))
        xs.append(np.linalg.lstsq(m2c, r.commands - 0.5, rcond=None)[0])
    xs = np.array(xs)
    k = np.arange(1, 31)[:, None]
    expected = -0.5 * m[None, :] * (1 - 0.9**k) / (1 - 0.9)
    assert np.allclose(xs, expected, rtol=1e-4, atol=1e-6)


def test_open_loop_reports_residual_without_moving_the_dm():
    pipe, _, _ = toy_pipeline()
    s = np.array([0.1, -0.1, 0.05, -0.05, 0.02, -0.02])
    r = pipe.step(frame_for(s))
    assert not r.closed and np.all(r.commands == 0.5) and r.wfe > 0


def test_modes_gain_leak_change_while_running_and_bad_values_are_refused():
    pipe, _, _ = toy_pipeline(n_modes=3)
    pipe.close()
    pipe.configure(n_modes=2, gain=0.3)
    assert pipe.n_modes == 2 and pipe.step(frame_for(np.zeros(6))).residual.shape == (2,)
    with pytest.raises(ValueError, match="n_modes"):
        pipe.configure(n_modes=4)
    with pytest.raises(ValidationError, match="gain"):
        pipe.configure(gain=-1)
    with pytest.raises(ValidationError, match="leak"):
        pipe.configure(leak=1.5)
    assert pipe.config.gain == 0.3 and pipe.n_modes == 2  # nothing half-applied


def test_prepared_settings_change_nothing_until_installed():
    """``prepare`` (slow: a pseudo-inverse) runs beside the frame path; only ``install`` swaps."""
    pipe, _, _ = toy_pipeline(gain=0.5)
    twin, _, _ = toy_pipeline(gain=0.5)
    pipe.close(), twin.close()
    frame = frame_for(np.array([0.1, -0.1, 0.05, -0.05, 0.02, -0.02]))
    control = pipe.prepare(gain=0.2, n_modes=2)
    assert pipe.config.gain == 0.5 and pipe.n_modes == 3
    assert np.array_equal(pipe.step(frame).commands, twin.step(frame).commands)
    pipe.install(control)
    twin.configure(gain=0.2, n_modes=2)
    assert pipe.config == twin.config and np.array_equal(pipe.step(frame).commands, twin.step(frame).commands)
    # a gain change reuses the last pseudo-inverses: the same matrices as a pipeline built with it
    pipe.configure(gain=0.7)
    fresh, _, _ = toy_pipeline(gain=0.7, n_modes=2)
    assert all(np.array_equal(getattr(pipe.prepare(), f), getattr(fresh.prepare(), f))
               for f in ("cm_act", "cm_bias", "cm_ref", "proj", "weights"))
    other = Pipeline(np.ones((2, 4), bool), np.ones(8), np.eye(8, 3), np.eye(4, 3), np.full(4, 0.5), LoopConfig(n_modes=3))
    with pytest.raises(ValueError, match="another calibration"):
        pipe.install(other.prepare())


def test_another_control_law_plugs_in_and_keeps_the_measurement():
    """``AveragingIntegrator``: a constant correction y moves the DM by y/2, then by y at every frame."""
    pipe, im, m2c = toy_pipeline(gain=0.5)
    avg = AveragingIntegrator(np.ones((2, 3), bool), np.ones(6), im, m2c, np.full(4, 0.5),
                              LoopConfig(gain=0.5, leak=1.0, n_modes=3))
    s = np.array([0.1, -0.1, 0.05, -0.05, 0.02, -0.02])
    pipe.close(), avg.close()
    for k in range(1, 5):
        base, new = pipe.step(frame_for(s)), avg.step(frame_for(s))
        y = -(base.commands - 0.5) / k  # the integrator's step: k y after k frames
        np.testing.assert_allclose(new.commands - 0.5, -(k - 0.5) * y, rtol=1e-5, atol=1e-7)
        np.testing.assert_array_equal(new.residual, base.residual)  # the telemetry is the sensor's
    avg.open(reset=True)
    avg.close()
    np.testing.assert_allclose(avg.step(frame_for(s)).commands - 0.5, -0.5 * y, rtol=1e-5, atol=1e-7)


def test_the_controller_setting_names_what_is_wrong():
    for path, words in (("nope", "module:Class"), ("rtc.nothing:X", "cannot import"),
                        ("rtc.controllers:Nope", "has no"), ("rtc.controllers:resolve", "not a subclass")):
        with pytest.raises(ValidationError, match=words) as err:
            LoopConfig(controller=path)
        assert "controller" in str(err.value)


def test_non_finite_frame_is_rejected_and_last_command_held():
    pipe, _, _ = toy_pipeline()
    pipe.close()
    r1 = pipe.step(frame_for(np.full(6, 0.01) * np.arange(6)))
    bad = frame_for(np.zeros(6))
    bad[0, 0] = np.nan
    r2 = pipe.step(bad)
    assert "rejected" in r2.event and np.array_equal(r2.commands, r1.commands)


def test_diverging_loop_opens_itself():
    # a wrong-sign gain makes the integrator run away on a constant error
    pipe, im, m2c = toy_pipeline(gain=1.9, safety=SafetyConfig(window=5, max_command_rms=0.05))
    pipe.close(open_loop_level=0.01)
    s = np.array([0.3, -0.3, 0.2, -0.2, 0.1, -0.1])
    events = []
    for _ in range(200):
        r = pipe.step(frame_for(s))
        # simulate a sensor whose response got inverted: feed back the error growing with commands
        s = s * 1.05
        if r.event:
            events.append(r.event)
            break
    assert events and "loop opened" in events[0]
    assert not pipe.closed and np.all(pipe.commands == 0.5)


def test_loop_config_rejects_bad_values_naming_the_field():
    with pytest.raises(ValidationError, match="gain"):
        LoopConfig(gain=-0.1)
    with pytest.raises(ValidationError, match="n_modes"):
        LoopConfig(n_modes=0)
    with pytest.raises(ValidationError, match="rate_hz"):
        LoopConfig(rate_hz=0)


def test_react_equals_the_matrix_product_on_the_signal():
    """The folded critical path is the same arithmetic as CM_act @ signal."""
    pipe, im, m2c = toy_pipeline(gain=0.4, bias=37.0)
    s = np.array([0.1, -0.1, 0.05, -0.05, 0.02, -0.02])
    frame = frame_for(s) * 1000 + 37
    pipe.close()
    u = pipe.react(frame) - 0.5
    expected = -(m2c * 0.4) @ np.linalg.pinv(im) @ s
    assert np.allclose(u, expected, rtol=1e-4, atol=1e-7)


def test_loop_stats_per_mode_window_spans_the_windows_that_skip_it() -> None:
    from rtc.telemetry import LoopStats
    stats = LoopStats(settle_frames=0)
    for r in (1.0, 3.0):
        stats.add(r, np.full(4, r), closed=False)
    wfe, rms, n = stats.take_window(modes=False)
    assert (wfe, rms, n) == (2.0, [], 2)
    stats.add(5.0, np.full(4, 5.0), closed=False)
    wfe, rms, n = stats.take_window()
    assert wfe == 5.0 and n == 1  # the mean over its own window
    assert rms == pytest.approx([np.sqrt((1 + 9 + 25) / 3)] * 4)  # the RMS over all three frames
    stats.add(2.0, np.full(4, 2.0), closed=False)
    assert stats.take_window()[1] == pytest.approx([2.0] * 4)  # a new window


def test_review_snapshots_from_before_the_loop_was_reclosed_leave_the_safety_test_alone() -> None:
    # the compiled loop's reviews run behind it on a thread of their own: a frame handled before a control
    # verb opened or closed the loop must not feed the new closing's divergence test
    pipeline = toy_pipeline()[0]
    window = pipeline.safety.config.window
    n_act = pipeline.flat.size

    def snapshots(n: int, generation: int):
        y = np.full((n, n_act), 0.01, np.float32)
        commands = np.tile(pipeline.commands, (n, 1))
        return pipeline.review_snapshots(y, commands, np.zeros(n, np.int64), np.ones(n, bool),
                                         np.full(n, generation, np.int64))

    pipeline.close(open_loop_level=1e-12)
    old = pipeline.generation
    residual, wfe, current, tripped, reason = snapshots(3, old)
    assert current.all() and (wfe > 0).all() and tripped == -1  # the window is not full yet
    expected = (np.full(n_act, 0.01, np.float32) @ pipeline._control.proj.T) * pipeline._control.weights
    np.testing.assert_allclose(residual[0], expected, rtol=1e-6)
    pipeline.open(reset=False)
    pipeline.close(open_loop_level=1e-12)
    assert pipeline.generation != old
    residual, wfe, current, tripped, reason = snapshots(3 * window, old)  # three stale divergent windows
    assert not current.any() and tripped == -1 and reason is None
    residual, wfe, current, tripped, reason = snapshots(window + 5, pipeline.generation)  # this closing's
    assert current.all() and tripped == window - 1 and "open-loop level" in reason
    assert pipeline.closed  # the caller opens it, under the frame lock
