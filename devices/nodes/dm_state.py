"""What the DM holds now, asked over the bus: how a camera node starts with the mirror as it is."""
from __future__ import annotations

import logging

import numpy as np

from rtc.transport import bus
from rtc.transport.shell import Shell

log = logging.getLogger(__name__)


def dm_state_now(shell: Shell, flat: np.ndarray, timeout_s: float = 1.0) -> tuple[int, np.ndarray]:
    """(frame, commands) the DM holds now, asked over the bus; (-1, ``flat``) if it does not answer.

    A camera starting (or restarting) takes the mirror as it is, before any state message arrives.
    """
    try:
        state = bus.query_json(shell.session, shell.topics.state("dm"), timeout_s=timeout_s)
        return int(state["frame"]), np.asarray(state["commands"], dtype=np.float32)
    except (TimeoutError, bus.RemoteError, KeyError, TypeError):
        log.warning("no DM state available; assuming the mid-stroke flat until one arrives")
        return -1, np.asarray(flat, dtype=np.float32)
