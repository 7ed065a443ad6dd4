"""Zenoh key expressions of the bench.

Every stream, queryable and liveliness token lives under one root (``ghost``)
so that a test, or a second bench on the same host, can use another root and
never see this one. The module-level constants use :data:`ROOT`; the
functions take ``root=`` for isolation.

Layout (see DESIGN.md, "Wire conventions")::

    ghost/wfs/frame          WFS camera frames (2D)
    ghost/dm/command         DM command vectors (1D, normalised 0..1)
    ghost/dm/state           DM state actually applied
    ghost/slm/phase          SLM phase screens (2D)
    ghost/sci/frame          science camera frames (2D)
    ghost/rtc/telemetry      RTC telemetry (arrays or JSON)
    ghost/rtc/events         RTC events (JSON)
    ghost/clock/tick         lockstep clock
    ghost/alive/<node>       liveliness token of each node
    ghost/<node>/config      queryable: node configuration (JSON)
    ghost/<node>/state       queryable: node state (JSON)
    ghost/rtc/control/**     queryable: RTC control verbs (JSON)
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
