"""Zenoh key expressions of the bench.

Every stream, queryable and liveliness token lives under one root (``ghost``)
so that a test, or a second bench on the same host, can use another root and
never see this one. The module-level constants use :data:`ROOT`; the
functions take ``root=`` for isolation.

The topic table (every key, its payload and its header fields) is kept once,
in docs/protocol.md; tests/test_docs.py holds it against this module.

Frame counters: WFS exposures count periods since the bench epoch (the
supervisor's start, or the Unix epoch), calibration pokes from 2**48,
DM-local states from 2**49, RTC commands no frame caused from 2**50 (``rtc.transport.shell``).
"""

from __future__ import annotations

ROOT = "ghost"


def key(*parts: str, root: str = ROOT) -> str:
    """Join key-expression chunks under a root.

    Parameters
    ----------
    *parts : str
        Chunks such as ``"wfs", "frame"``; chunks may themselves contain
        ``/`` and wildcards (``*``, ``**``).
    root : str, optional
        Root prefix, ``"ghost"`` by default. Tests pass a unique root.

    Returns
    -------
    str
        The key expression, e.g. ``"ghost/wfs/frame"``.

    Raises
    ------
    ValueError
        If a chunk is empty or starts/ends with ``/``.
    """
    chunks = [root, *parts]
    for chunk in chunks:
        if not chunk or chunk.startswith("/") or chunk.endswith("/"):
            raise ValueError(f"invalid key-expression chunk {chunk!r} in {chunks!r}")
    return "/".join(chunks)


def alive(node: str, root: str = ROOT) -> str:
    """Liveliness key of a node, ``<root>/alive/<node>``."""
    return key("alive", node, root=root)


def node_config(node: str, root: str = ROOT) -> str:
    """Configuration queryable of a node, ``<root>/<node>/config``."""
    return key(node, "config", root=root)


def node_state(node: str, root: str = ROOT) -> str:
    """State queryable of a node, ``<root>/<node>/state``."""
    return key(node, "state", root=root)


def rtc_control(verb: str = "**", root: str = ROOT) -> str:
    """RTC control queryable (``verb="**"``) or one control verb's key."""
    return key("rtc", "control", verb, root=root)


def everything(root: str = ROOT) -> str:
    """Key expression matching every stream under the root, ``<root>/**``."""
    return key("**", root=root)


WFS_FRAME = key("wfs", "frame")
DM_COMMAND = key("dm", "command")
DM_STATE = key("dm", "state")
SLM_PHASE = key("slm", "phase")
SCI_FRAME = key("sci", "frame")
RTC_TELEMETRY = key("rtc", "telemetry")
RTC_EVENTS = key("rtc", "events")
CLOCK_TICK = key("clock", "tick")
RTC_CONTROL = rtc_control()
ALL = everything()


class Topics:
    """Every key of one bench under ``root`` (the module constants are ``Topics()``'s)."""

    def __init__(self, root: str = ROOT) -> None:
        self.root = root
        self.wfs_frame = key("wfs", "frame", root=root)
        self.dm_command = key("dm", "command", root=root)
        self.dm_state = key("dm", "state", root=root)
        self.dm_events = key("dm", "events", root=root)
        self.slm_phase = key("slm", "phase", root=root)
        self.sci_frame = key("sci", "frame", root=root)
        self.rtc_telemetry = key("rtc", "telemetry", root=root)
        self.rtc_events = key("rtc", "events", root=root)
        self.rtc_residual = key("rtc", "residual", root=root)
        self.rtc_latency = key("rtc", "latency", root=root)
        self.clock_tick = key("clock", "tick", root=root)
        self.policy_act = key("policy", "act", root=root)
        self.supervisor_events = key("supervisor", "events", root=root)
        self.everything = everything(root)

    def control(self, node: str, verb: str = "**") -> str:
        """Control queryable of a node: ``<root>/<node>/control/<verb>``."""
        return key(node, "control", verb, root=self.root)

    def config(self, node: str) -> str:
        return node_config(node, self.root)

    def state(self, node: str) -> str:
        return node_state(node, self.root)

    def alive(self, node: str) -> str:
        return alive(node, self.root)
