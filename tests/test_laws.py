"""The control laws of rtc/laws: modal integrator, predictive law, optimised modal gains, their settings."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from rtc.config import LoopConfig
from rtc.controllers import NAMES, resolve
from rtc.laws.modal import ModalIntegrator
from rtc.laws.modal_gains import GAINS, optimise, rejection
from rtc.laws.policy import PolicyLaw, observation_layout, split_observation
from rtc.laws.predictive import PredictiveLaw
from rtc.pipeline import Pipeline

N_PIX, N_MODES, N_ACT = 40, 6, 10


def toy(cls: type[Pipeline], flux_free: bool = False, flat: np.ndarray | None = None,
        **loop: object) -> tuple[Pipeline, np.ndarray, np.ndarray]:
    """A linear sensor (``N_PIX`` pixels) of ``N_MODES`` modes and a DM of ``N_ACT`` actuators. ``flux_free``:
    no mode changes the total flux (as in the ZWFS, which moves light between pixels), so the pipeline's flux
    normalisation does not couple the modes."""
    rng = np.random.default_rng(1)
    im = rng.normal(size=(N_PIX, N_MODES))
    if flux_free:
        im -= im.mean(axis=0)
    m2c = rng.normal(size=(N_ACT, N_MODES)) * 0.01
    cfg = LoopConfig(**{"gain": 0.5, "leak": 1.0, "n_modes": N_MODES, **loop})
    flat = np.full(N_ACT, 0.5) if flat is None else flat
    return cls(np.ones(N_PIX, bool), np.ones(N_PIX), im, m2c, flat, cfg), im, m2c


def run_plant(pipe: Pipeline, im: np.ndarray, m2c: np.ndarray, phi: np.ndarray, close_at: int,
              seen: np.ndarray | float = 1.0, events: list | None = None,
              optical_gain: np.ndarray | float = 1.0) -> np.ndarray:
    """The toy bench with one frame of delay: frame k sees ``phi_k`` plus the DM of step k-1 (each mode of the
    DM times ``seen``: the sensor's response to it, 1 as calibrated), each mode of the sum read times
    ``optical_gain``. Returns the true modal residual of every frame; the pipeline's events go to ``events``."""
    applied = pipe.commands.copy()
    out = []
    for k, p in enumerate(phi):
        if k == close_at:
            pipe.close()
        a = np.linalg.lstsq(m2c, applied - 0.5, rcond=None)[0]
        out.append(p + a)
        result = pipe.step((1.0 + im @ (optical_gain * (p + seen * a))).astype(np.float32))
        if result.event and events is not None:
            events.append((k, result.event))
        applied = result.commands.copy()
    return np.array(out)


def test_the_modal_integrator_is_the_integrator() -> None:
    base, im, m2c = toy(Pipeline, leak=0.95)
    modal, _, _ = toy(ModalIntegrator, leak=0.95)
    rng = np.random.default_rng(2)
    phi = rng.normal(scale=0.01, size=(60, N_MODES))
    a, b = run_plant(base, im, m2c, phi, 10), run_plant(modal, im, m2c, phi, 10)
    np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-5)  # float32 frames: 1e-5 of a 1e-2 signal
    np.testing.assert_allclose(modal.commands, base.commands, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(modal.telemetry()[0], base.telemetry()[0], rtol=1e-3, atol=1e-8)


def test_the_predictive_law_learns_predictable_turbulence_and_beats_the_integrator() -> None:
    """Sinusoids (perfectly predictable by an order-2 filter): the integrator lags them, the predictor not."""
    k = np.arange(3000)[:, None]
    phi = 0.01 * np.sin(2 * np.pi * k * np.linspace(0.01, 0.06, N_MODES)[None, :] + np.arange(N_MODES))
    integ, im, m2c = toy(Pipeline, gain=0.5, leak=0.99)
    pred, _, _ = toy(PredictiveLaw, gain=0.5, leak=0.99, controller="predictive",
                     law={"order": 4, "warmup": 500, "refit_modes": 2, "forget": 0.999})
    r_int = run_plant(integ, im, m2c, phi, 200)[1500:]
    r_pred = run_plant(pred, im, m2c, phi, 200)[1500:]
    assert pred.learned == 3000 and pred.describe()["predicting"]
    rms_int, rms_pred = np.sqrt(np.mean(r_int**2)), np.sqrt(np.mean(r_pred**2))
    assert rms_pred < 0.05 * rms_int, (rms_pred, rms_int)
    pred.open(reset=True)  # opening keeps what it learned
    assert pred.learned == 3000


def test_the_predictive_laws_guard_hands_a_mode_the_sensor_barely_sees_back_to_the_integrator() -> None:
    """A mode the sensor sees at 2 % of its calibrated response (the ZWFS at 34 m/s, docs/results.md): the
    POL estimate keeps the DM's own offset in it and the predictor re-applies it, so its command grows until
    the loop opens; the guard hands the loop back to the integrator (which the leak keeps stable) first."""
    k = np.arange(1500)[:, None]
    phi = 0.01 * np.sin(2 * np.pi * k * np.linspace(0.01, 0.06, N_MODES)[None, :] + np.arange(N_MODES))
    seen = np.array([1.0] * (N_MODES - 1) + [0.02])
    law = {"order": 4, "warmup": 300, "refit_modes": 2}
    runs = {}
    for name, fallback in (("unguarded", 1e9), ("guarded", 2.0)):
        pred, im, m2c = toy(PredictiveLaw, gain=0.5, leak=0.99, controller="predictive",
                            law={**law, "fallback": fallback})
        events: list = []
        residual = run_plant(pred, im, m2c, phi, 200, seen=seen, events=events)
        runs[name] = (pred, events, residual)
    pred, events, _ = runs["unguarded"]
    assert [e for _, e in events if "command RMS" in e] and not pred.closed and pred.fallbacks == 0
    pred, events, residual = runs["guarded"]
    assert events == [] and pred.closed and pred.describe()["fell_back"] and pred.fallbacks == 1
    assert np.sqrt(np.mean(residual[-300:] ** 2)) < np.sqrt(np.mean(phi ** 2))  # still correcting
    pred.open(reset=True)  # a new closing tries the prediction again
    assert not pred.fell_back and pred.fallbacks == 1


def test_the_predictive_laws_dither_measures_each_bins_optical_gain() -> None:
    """The sensor reads each mode times its optical gain, 1 in the first three modes and 0.4 in the last three
    (the ZWFS's response shrinking with the residual): a dither of 0.3 of the residual measures both groups'
    gains, and the law stays closed and corrects; without a dither the gain is taken as 1."""
    k = np.arange(4000)[:, None]
    noise = np.random.default_rng(5).normal(scale=0.001, size=(4000, N_MODES))
    phi = 0.01 * np.sin(2 * np.pi * k * np.linspace(0.01, 0.06, N_MODES)[None, :] + np.arange(N_MODES)) + noise
    g = np.array([1.0] * 3 + [0.4] * 3)
    law = {"order": 4, "warmup": 500, "refit_modes": 2, "gain_bins": 2, "gain_memory": 2000}
    pred, im, m2c = toy(PredictiveLaw, True, gain=0.5, leak=0.99, controller="predictive",
                        law={**law, "dither": 0.3})
    residual = run_plant(pred, im, m2c, phi, 200, optical_gain=g)
    state = pred.describe()
    np.testing.assert_allclose(state["optical_gain"], [1.0, 0.4], rtol=0.15)  # its noise: 1/(0.3 sqrt(3 x 2000))
    assert pred.closed and state["predicting"]
    assert np.sqrt(np.mean(residual[-1000:] ** 2)) < 0.3 * np.sqrt(np.mean(phi ** 2))
    plain, _, _ = toy(PredictiveLaw, True, gain=0.5, leak=0.99, controller="predictive", law=law)
    run_plant(plain, im, m2c, phi[:600], 200, optical_gain=g)
    assert plain.describe()["optical_gain"] == [1.0, 1.0]


@pytest.mark.parametrize("near_stroke", [False, True])
@pytest.mark.parametrize("name,matrix", [("predictive", "float32"), ("spc", "float32"), ("predictive", "int8")])
def test_the_predictive_laws_compiled_frame_is_its_python_frame_bit_for_bit(name: str, matrix: str,
                                                                            near_stroke: bool) -> None:
    """``rtc.laws.predictive.react`` (one compiled call, the RTC's compiled loop's) against the law's frame in
    Python, on frames from open loop through warm-up, the guard's reference, prediction, a fallback (a mode
    the sensor barely sees), an opening and a second closing: the same commands, offsets and state, bit for
    bit, frame for frame. ``near_stroke``: two actuators' flat near the ends of their stroke, so that the
    commands are clipped."""
    from rtc.laws.spc import SubspacePredictiveLaw

    base = SubspacePredictiveLaw if name == "spc" else PredictiveLaw
    python = type("PythonFrame", (base,), {"compiled": property(lambda self: False)})
    k = np.arange(900)[:, None]
    phi = 0.01 * np.sin(2 * np.pi * k * np.linspace(0.01, 0.06, N_MODES)[None, :] + np.arange(N_MODES))
    seen = np.array([1.0] * (N_MODES - 1) + [0.02])
    law = {"order": 3, "warmup": 150, "refit_modes": 2, "reference": 40}
    flat = np.full(N_ACT, 0.5)
    if near_stroke:
        flat[:2] = 1.0 - 2e-4, 2e-4
    safety = {"max_clipped_fraction": 0.5}  # the clipped actuators do not open the loop
    pipes = [toy(cls, flat=flat, gain=0.5, leak=0.99, controller=name, law=law, matrix=matrix, safety=safety)[0]
             for cls in (base, python)]
    assert pipes[0].compiled and not pipes[1].compiled
    stored = {"float32": (np.float32, 0), "int8": (np.int8, N_MODES)}[matrix]  # both products, as loop.matrix says
    assert (pipes[0]._control.modal.dtype, pipes[0]._control.modal_scale.size) == stored
    _, im, m2c = toy(Pipeline)
    applied, clipped = pipes[0].commands.copy(), 0
    for i, p in enumerate(phi):
        if i in (60, 700):
            for pipe in pipes:
                pipe.close()
        if i == 600:
            for pipe in pipes:
                pipe.open(reset=True)
        a = np.linalg.lstsq(m2c, applied - flat, rcond=None)[0]
        frame = (1.0 + im @ (p + seen * a)).astype(np.float32)
        out = [pipe.step(frame) for pipe in pipes]
        np.testing.assert_array_equal(out[0].commands, out[1].commands, err_msg=f"frame {i}")
        np.testing.assert_array_equal(out[0].residual, out[1].residual, err_msg=f"frame {i}")
        assert (out[0].closed, out[0].event, out[0].n_clipped) == (out[1].closed, out[1].event, out[1].n_clipped)
        clipped += out[0].n_clipped > 0
        applied = out[0].commands.copy()
    compiled, python_ = pipes
    np.testing.assert_array_equal(compiled.offset, python_.offset)
    for attr in ("_a", "_hist", "_rr", "_rb", "_w", "_pred", "_s"):
        np.testing.assert_array_equal(getattr(compiled, attr), getattr(python_, attr), err_msg=attr)
    assert compiled.describe() == python_.describe()
    assert compiled.learned == len(phi)
    if near_stroke:
        assert clipped > 10  # the run went through clipped commands
    else:
        assert compiled.fallbacks >= 1 and clipped == 0  # through a fallback


def test_a_modal_laws_int8_matrices_stay_within_their_quantisation_of_float32() -> None:
    """``loop.matrix = int8`` stores both modal products as int8 rows (a quarter of the bytes): the loop's
    residual stays within the rounding of 127 levels a row of the float32 run's."""
    rng = np.random.default_rng(4)
    phi = rng.normal(scale=0.01, size=(200, N_MODES))
    runs = {}
    for matrix in ("float32", "int8"):
        pipe, im, m2c = toy(ModalIntegrator, leak=0.95, matrix=matrix)
        runs[matrix] = run_plant(pipe, im, m2c, phi, 20)
    np.testing.assert_allclose(runs["int8"], runs["float32"], atol=np.abs(phi).max() / 127)  # one level
    assert not np.array_equal(runs["int8"], runs["float32"])  # the int8 products did run


def test_the_predictive_law_is_the_integrator_until_warmed_up() -> None:
    integ, im, m2c = toy(Pipeline, gain=0.5, leak=0.99)
    pred, _, _ = toy(PredictiveLaw, gain=0.5, leak=0.99, controller="predictive", law={"warmup": 10_000})
    rng = np.random.default_rng(3)
    phi = rng.normal(scale=0.01, size=(80, N_MODES))
    np.testing.assert_allclose(run_plant(pred, im, m2c, phi, 5), run_plant(integ, im, m2c, phi, 5),
                               rtol=1e-3, atol=1e-5)  # float32 frames: 1e-5 of a 1e-2 signal


def test_law_names_and_parameters_are_validated_naming_the_field() -> None:
    assert resolve("predictive") is PredictiveLaw and set(NAMES) >= {"integrator", "predictive", "policy"}
    with pytest.raises(ValidationError, match="order"):
        LoopConfig(controller="predictive", law={"order": 0})
    with pytest.raises(ValidationError, match="extra|nope"):
        LoopConfig(controller="predictive", law={"nope": 1})
    with pytest.raises(ValidationError, match="takes no parameters"):
        LoopConfig(law={"order": 3})
    assert LoopConfig(controller="predictive", law={"order": 3}).law == {"order": 3}


class Scripted:
    """A policy that records what it is given and answers a fixed action (``bad``: the wrong size)."""

    def __init__(self, bad: bool = False) -> None:
        self.bad, self.seen, self.resets = bad, [], []

    def reset(self, n_modes: int) -> None:
        self.resets.append(n_modes)

    def act(self, obs: np.ndarray):
        self.seen.append(obs.copy())
        o = split_observation(obs)
        return np.zeros(o.residual.size + (1 if self.bad else 0), np.float32) - 0.001 if o.closed else None


def test_the_learning_hooks_example_policy_is_by_default_the_integrator() -> None:
    integ, im, m2c = toy(Pipeline, gain=0.5, leak=0.95)
    hook, _, _ = toy(PolicyLaw, gain=0.5, leak=0.95, controller="policy")
    rng = np.random.default_rng(5)
    phi = rng.normal(scale=0.01, size=(60, N_MODES))
    np.testing.assert_allclose(run_plant(hook, im, m2c, phi, 10), run_plant(integ, im, m2c, phi, 10),
                               rtol=1e-3, atol=1e-5)
    assert hook.describe()["actions"] == 50


def test_the_policy_sees_the_observation_space_and_a_bad_action_is_refused() -> None:
    hook, im, m2c = toy(PolicyLaw, gain=0.5, leak=0.95, controller="policy",
                        law={"policy": f"{__name__}:Scripted"})
    policy = hook._runner.policy
    phi = np.full((4, N_MODES), 0.01)
    run_plant(hook, im, m2c, phi, 2)
    assert len(policy.seen) == 4 and policy.resets == [N_MODES]
    first, closed = split_observation(policy.seen[0]), split_observation(policy.seen[3])
    assert policy.seen[0].size == observation_layout(N_MODES) and first.fresh and not first.closed
    frame = (1.0 + im @ phi[0]).astype(np.float32)  # flux-normalised, reference subtracted, CM applied, no gain
    np.testing.assert_allclose(first.residual, np.linalg.pinv(im) @ (frame * N_PIX / frame.sum() - 1.0), rtol=1e-4)
    assert closed.closed and not closed.fresh and closed.leak == pytest.approx(0.95)
    np.testing.assert_allclose(closed.applied, -0.001, rtol=1e-5)  # the action of the frame before
    np.testing.assert_allclose(closed.gains, 0.5)
    bad, _, _ = toy(PolicyLaw, controller="policy", law={"policy": f"{__name__}:Scripted", "bad": True})
    bad.close()
    with pytest.raises(ValueError, match="expected 6 finite"):
        bad.step(np.ones(N_PIX, np.float32))
    with pytest.raises(ValidationError, match="cannot import"):
        LoopConfig(controller="policy", law={"policy": "no.such:Policy"})


def simulate_integrator(phi: np.ndarray, noise: np.ndarray, gain: float, leak: float) -> np.ndarray:
    """The loop model of rtc/laws/modal_gains.py in the time domain: the measurements ``m_k``."""
    a = np.zeros(phi.shape[1])
    out = np.empty_like(phi)
    for k in range(phi.shape[0]):
        m = phi[k] + a + noise[k]
        out[k] = m
        a = leak * a - gain * m
    return out


def test_modal_gains_follow_the_signal_to_noise_ratio() -> None:
    rng = np.random.default_rng(4)
    t = 8192
    slow = np.zeros(t)
    for k in range(1, t):  # a slow AR(1) turbulence (correlation 0.995)
        slow[k] = 0.995 * slow[k - 1] + rng.normal(scale=0.1)
    phi = np.stack([slow, 0.3 * slow, 0.0 * slow], axis=1)
    noise = rng.normal(scale=0.05, size=(t, 3))
    ol = optimise(phi + noise, 0.99, None)
    assert ol.gains[0] > ol.gains[1] > ol.gains[2] == GAINS[0], ol.gains  # more signal, more gain; noise: none
    # from closed-loop telemetry at another gain, the same optimum (the rejection is divided out)
    cl = optimise(simulate_integrator(phi, noise, 0.3, 0.99), 0.99, 0.3)
    for mode in range(2):
        assert abs(np.log(cl.gains[mode] / ol.gains[mode])) < 0.25, (cl.gains, ol.gains)
    assert np.all(cl.residual_opt <= cl.residual_now * (1 + 1e-9))
    assert cl.factors(0.5) == pytest.approx(cl.gains / 0.5)


def test_the_rejection_is_the_loop_model() -> None:
    """``S`` at frequency 0 of a pure integrator is 0, and the time-domain loop's response matches ``S``."""
    assert abs(rejection(np.array([0.4]), 1.0, np.array([0.0]))[0, 0]) < 1e-12
    f = 0.05
    k = np.arange(4000)
    phi = np.sin(2 * np.pi * f * k)[:, None]
    m = simulate_integrator(phi, np.zeros_like(phi), 0.4, 0.99)[2000:, 0]
    ratio = np.sqrt(np.mean(m**2) / np.mean(phi[2000:, 0] ** 2))
    assert ratio == pytest.approx(abs(rejection(np.array([0.4]), 0.99, np.array([f]))[0, 0]), rel=0.02)


def test_the_data_driven_law_predicts_from_past_commands_too_and_beats_the_pol_predictor() -> None:
    """Predictable turbulence with measurement noise, read by a sensor whose optical gain is 0.6 in the last three
    modes: the data-driven law (POL values and past commands as regressors, rtc/laws/spc.py) learns what the POL
    model leaves out, and its residual is below the POL predictor's in both groups of modes."""
    from rtc.laws.spc import SubspacePredictiveLaw
    n = 4000
    k = np.arange(n)[:, None]
    noise = np.random.default_rng(5).normal(scale=0.001, size=(n, N_MODES))
    phi = 0.01 * np.sin(2 * np.pi * k * np.linspace(0.01, 0.06, N_MODES)[None, :] + np.arange(N_MODES)) + noise
    g = np.array([1.0] * 3 + [0.6] * 3)
    law = {"order": 4, "warmup": 500, "refit_modes": 2}
    rms = {}
    for name, cls in (("predictive", PredictiveLaw), ("spc", SubspacePredictiveLaw)):
        pipe, im, m2c = toy(cls, True, gain=0.5, leak=0.99, controller=name, law=law)
        residual = run_plant(pipe, im, m2c, phi, 200, optical_gain=g)[-1500:]
        assert pipe.closed and pipe.describe()["predicting"]
        rms[name] = np.sqrt(np.mean(residual[:, :3] ** 2)), np.sqrt(np.mean(residual[:, 3:] ** 2))
    assert rms["spc"][0] < 0.95 * rms["predictive"][0] and rms["spc"][1] < 0.95 * rms["predictive"][1], rms
    assert pipe.describe()["command_filter_sum_mean"] != 0.0
    assert NAMES["spc"] == "rtc.laws.spc:SubspacePredictiveLaw" and resolve("spc") is SubspacePredictiveLaw
