"""The learning hook: an external policy as the control law, at the loop rate.

A policy is any object with ``reset(n_modes)`` and ``act(obs) -> action``,
named ``"module:Class"`` in ``loop.law.policy`` and built with the other keys
of ``loop.law`` as keyword arguments (e.g. ``weights = "filters.npz"``).
:class:`PolicyLaw` runs it in the RTC's frame path, through the modal path of
:class:`rtc.laws.modal.ModalLaw`:

- **observation** (float32 vector of ``3 n + 3``, :func:`observation_layout`):
  the modal residual measured this frame ``m`` (command units, no gain; the
  sensor reads ``m = phi + a``), the modal offset ``a`` the DM held during
  the frame, the loop's per-mode gains (``loop.gain`` times the modal gains),
  then the leak, 1.0 if the loop is closed, and 1.0 on the first frame after
  a reset (the policy should forget its past);
- **action** (float32 vector of ``n``): the modal offset for the next frame,
  or ``None`` (open loop: ignored). ``M2C_N`` turns it into actuator offsets,
  clipped to the DM's range; the divergence test and the open/close verbs
  stay the pipeline's.

With ``loop.law.remote = true`` the policy runs in a process of its own, the
``policy`` node (``ghost node run policy``; ``ghost up`` starts it): the RTC
node hands the law a :class:`Policy` that asks that node over the bus for
each action (``rtc/node/policy.py``), within ``timeout_ms`` in real time (a
late action holds the last one, counted). In lockstep it waits, so the bus
and the in-process run give the same commands, frame for frame.

:class:`LinearPolicy` is the example shipped: per-mode linear filters over the
last ``order`` residuals and actions, with weights from an ``.npz`` file
(arrays ``b`` and ``a``, ``(n, order)``), by default the leaky integrator
itself. A policy trained elsewhere (a torch module, PO4AO's model-based
policy) plugs in the same way: wrap its forward pass in ``act``.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from rtc.laws.modal import ModalLaw

DEFAULT_POLICY = "rtc.laws.policy:LinearPolicy"


class Policy(Protocol):
    """What :class:`PolicyLaw` runs: ``reset`` on a new episode (and a new number of modes), ``act`` per frame."""

    def reset(self, n_modes: int) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray | None: ...


@dataclass(frozen=True)
class Observation:
    """The observation vector, split (views, no copies)."""

    residual: np.ndarray  # (n,) the modal residual measured this frame, command units
    applied: np.ndarray  # (n,) the modal offset on the DM during the frame
    gains: np.ndarray  # (n,) the loop's per-mode gains
    leak: float
    closed: bool
    fresh: bool  # the first frame since a reset


def observation_layout(n_modes: int) -> int:
    """The observation's length for ``n_modes`` modes: residual, applied, gains (``n`` each), leak, closed, fresh."""
    return 3 * n_modes + 3


def split_observation(obs: np.ndarray) -> Observation:
    """:class:`Observation` of a vector laid out as :func:`observation_layout` says."""
    n, rest = divmod(obs.size - 3, 3)
    if rest or n < 1:
        raise ValueError(f"an observation has 3 n + 3 values; got {obs.size}")
    return Observation(obs[:n], obs[n:2 * n], obs[2 * n:3 * n], float(obs[3 * n]), bool(obs[3 * n + 1] > 0.5),
                       bool(obs[3 * n + 2] > 0.5))


class PolicyParams(BaseModel):
    """``loop.law`` of the policy law; keys it does not name go to the policy's constructor."""

    model_config = ConfigDict(extra="allow", frozen=True)

    policy: str = Field(DEFAULT_POLICY, description="the policy, 'module:Class' (reset(n_modes), act(obs))")
    remote: bool = Field(False, description="run the policy in the policy node, over the bus")
    timeout_ms: float = Field(2.0, gt=0.0, le=10_000.0,
                              description="real time: a remote action later than this holds the last one")

    @field_validator("policy")
    @classmethod
    def _importable(cls, value: str) -> str:
        policy_class(value)
        return value

    def policy_kwargs(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


def policy_class(path: str) -> type:
    """The class ``"module:Class"`` names; ``ValueError`` saying what is wrong otherwise."""
    module, _, name = path.partition(":")
    try:
        cls = getattr(importlib.import_module(module), name, None) if module and name else None
    except ImportError as exc:
        raise ValueError(f"loop.law.policy: cannot import {module!r} ({exc})") from None
    if not isinstance(cls, type):
        raise ValueError(f"loop.law.policy: expected 'module:Class' naming a class, got {path!r}")
    return cls


def build_policy(params: PolicyParams) -> Policy:
    """The policy ``params.policy`` names, built with the extra keys of ``loop.law``."""
    policy = policy_class(params.policy)(**params.policy_kwargs())
    if not (callable(getattr(policy, "act", None)) and callable(getattr(policy, "reset", None))):
        raise ValueError(f"loop.law.policy: {params.policy} has no reset(n_modes) and act(obs)")
    return policy


class PolicyRunner:
    """One policy behind the observation vector: resets it when asked (or on a new size), checks its action.

    The same code runs the policy in-process and in the policy node, so both give the same actions.
    """

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self.n_modes = 0
        self.bad_actions = 0

    def act(self, obs: np.ndarray) -> np.ndarray | None:
        o = split_observation(obs)
        n = o.residual.size
        if o.fresh or n != self.n_modes:
            self.policy.reset(n)
            self.n_modes = n
        action = self.policy.act(obs)
        if action is None or not o.closed:
            return None
        action = np.asarray(action, dtype=np.float32).reshape(-1)
        if action.size != n or not np.isfinite(action).all():
            self.bad_actions += 1
            raise ValueError(f"the policy's action has {action.size} values (finite: {np.isfinite(action).all()}); "
                             f"expected {n} finite modal offsets")
        return action


class PolicyLaw(ModalLaw):
    """An external policy as the law (module docstring); ``loop.law`` sets :class:`PolicyParams`.

    In-process the law builds the policy itself; with ``remote`` the composition root calls :meth:`attach`
    with a stand-in that asks the policy node (a law never imports the bus).
    """

    Params = PolicyParams

    def __init__(self, *args: object, **kwargs: object) -> None:
        self._runner: Any = None
        self.late = 0  # remote actions that did not come in time (the last action held)
        self.actions = 0
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        if not self.params.remote:
            self._runner = PolicyRunner(build_policy(self.params))

    def attach(self, runner: Any) -> None:
        """Run the policy through ``runner`` (``act(obs) -> action | None``; raising ``TimeoutError`` if late)."""
        self._runner = runner

    def reset_law(self, n_modes: int) -> None:
        self._obs = np.zeros(observation_layout(n_modes), np.float32)
        self._fresh = True

    def control(self, ym: np.ndarray, closed: bool) -> np.ndarray | None:
        if self._runner is None:
            raise RuntimeError("the policy law runs a remote policy, and none is attached (the RTC node attaches it)")
        g = self._control.gains
        n = g.size
        obs = self._obs
        np.divide(ym, g, out=obs[:n])
        obs[n:2 * n] = self._a
        obs[2 * n:3 * n] = g
        obs[3 * n:] = (self.leak, 1.0 if closed else 0.0, 1.0 if self._fresh else 0.0)
        self._fresh = False
        try:
            action = self._runner.act(obs)
        except TimeoutError:
            self.late += 1
            return self._a.copy() if closed else None
        if action is not None:
            self.actions += 1
        return action

    def describe(self) -> dict:
        return {"policy": self.params.policy, "remote": self.params.remote, "actions": self.actions,
                "late": self.late}


class LinearPolicy:
    """Per-mode linear filters: ``a_{k+1} = sum_j A[:, j] a_{k-j} - sum_j B[:, j] m_{k-j}``.

    Parameters
    ----------
    weights : str, optional
        An ``.npz`` with arrays ``a`` and ``b``, each ``(n_modes, order)``; without it the filter is the leaky
        integrator (``A = [leak]``, ``B = [gain]``, read from the observation), so the example closes the loop.
    """

    def __init__(self, weights: str = "") -> None:
        self._file: tuple[np.ndarray, np.ndarray] | None = None
        if weights:
            path = Path(weights).expanduser()
            try:
                with np.load(path) as f:
                    a, b = np.asarray(f["a"], np.float32), np.asarray(f["b"], np.float32)
            except (OSError, KeyError, ValueError) as exc:
                raise ValueError(f"LinearPolicy: cannot read arrays 'a' and 'b' from {path} ({exc})") from None
            if a.ndim != 2 or a.shape != b.shape:
                raise ValueError(f"LinearPolicy: {path}: 'a' {a.shape} and 'b' {b.shape} must be (n_modes, order)")
            self._file = (a, b)
        self.reset(1)

    def reset(self, n_modes: int) -> None:
        order = self._file[0].shape[1] if self._file is not None else 1
        if self._file is not None and self._file[0].shape[0] < n_modes:
            raise ValueError(f"LinearPolicy: the weights cover {self._file[0].shape[0]} modes, the loop runs {n_modes}")
        self._m = np.zeros((n_modes, order), np.float32)  # the last residuals, newest first
        self._a = np.zeros((n_modes, order), np.float32)  # the last actions
        self._n = n_modes

    def act(self, obs: np.ndarray) -> np.ndarray | None:
        o = split_observation(obs)
        self._m[:, 1:] = self._m[:, :-1]
        self._m[:, 0] = o.residual
        self._a[:, 1:] = self._a[:, :-1]
        self._a[:, 0] = o.applied
        if self._file is None:
            a_w = np.full((self._n, 1), o.leak, np.float32)
            b_w = o.gains[:, None]
        else:
            a_w, b_w = self._file[0][:self._n], self._file[1][:self._n]
        action = (a_w * self._a).sum(axis=1, dtype=np.float32) - (b_w * self._m).sum(axis=1, dtype=np.float32)
        return action.astype(np.float32) if o.closed else None
