"""The learning hook over the bus: the policy node, and the RTC's stand-in that asks it for actions.

The RTC's :class:`rtc.laws.policy.PolicyLaw` with ``loop.law.remote`` gets a
:class:`BusPolicy` (the composition root attaches it): each frame it sends
the observation vector to ``<root>/policy/act`` as a wire sample (float32,
frame = the RTC's count of observations) and takes the reply's action, a
float32 sample of ``n`` (empty: no action, open loop).

- Real time: an action not back within ``loop.law.timeout_ms`` raises
  ``TimeoutError`` (the law holds the last action and counts it late).
- Lockstep: the RTC waits for the action, up to :data:`LOCKSTEP_WAIT_S`, also
  while the policy node is still starting (a query nobody answers is asked
  again), so the commands are those of the in-process run.

:class:`PolicyNode` serves that key with a :class:`rtc.laws.policy.PolicyRunner`
around the policy ``loop.law`` names, on Zenoh's receive thread: a node that
does nothing else. Run it on another host (``ghost node run policy``) to give
a heavy policy a machine of its own.
"""
from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from rtc.laws.policy import PolicyRunner
from rtc.transport import bus, wire
from rtc.transport.shell import NodeContext, Shell, rate_since

LOCKSTEP_WAIT_S = 30.0
RETRY_S = 0.01


class BusPolicy:
    """``act(obs)`` answered by the policy node (module docstring)."""

    def __init__(self, session: Any, key: str, timeout_ms: float, lockstep: bool) -> None:
        self.session, self.key = session, key
        self.timeout_s = timeout_ms / 1000.0
        self.lockstep = lockstep
        self.sent = 0

    def act(self, obs: np.ndarray) -> np.ndarray | None:
        frame = self.sent
        self.sent += 1
        if not self.lockstep:
            reply = bus.query_sample(self.session, self.key, obs, frame, self.timeout_s)
            if reply is None:
                raise TimeoutError(f"no action from {self.key} within {self.timeout_s * 1e3:.1f} ms")
        else:
            deadline = time.monotonic() + LOCKSTEP_WAIT_S
            while (reply := bus.query_sample(self.session, self.key, obs, frame, LOCKSTEP_WAIT_S)) is None:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"lockstep: no action from {self.key} within {LOCKSTEP_WAIT_S} s "
                                       "(is the policy node running?)")
                time.sleep(RETRY_S)
        if reply.frame != frame:
            raise RuntimeError(f"{self.key} answered observation {reply.frame} to observation {frame}")
        return None if reply.array.size == 0 else np.array(reply.array, dtype=np.float32)


class PolicyNode:
    """The policy process: ``<root>/policy/act`` answered with the policy's action."""

    name = "policy"

    def __init__(self, ctx: NodeContext, shell: Shell, runner: PolicyRunner, policy: str) -> None:
        self.ctx, self.shell, self.runner, self.policy = ctx, shell, runner, policy
        self.answered = 0
        self.t0_ns = time.time_ns()
        self._lock = threading.Lock()  # one observation at a time, in order
        shell.serve_samples(shell.topics.policy_act, self._act)

    def _act(self, sample: wire.Sample) -> tuple[np.ndarray, int]:
        with self._lock:
            action = self.runner.act(np.asarray(sample.array, dtype=np.float32).reshape(-1))
            self.answered += 1
        return (np.zeros(0, np.float32) if action is None else action), sample.frame

    def run(self, stop: threading.Event) -> None:
        stop.wait()

    def describe(self) -> dict[str, Any]:
        return {"policy": self.policy, "key": self.shell.topics.policy_act}

    def state(self) -> dict[str, Any]:
        return {"answered": self.answered, "per_s": rate_since(self.answered, self.t0_ns),
                "modes": self.runner.n_modes, "bad_actions": self.runner.bad_actions}

    def close(self) -> None:
        pass
