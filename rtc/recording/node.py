"""Recorder node: every stream of the bench to one MCAP file (``rtc.recording.recorder``).

The recording explains itself: the bench configuration goes in the
``bench`` metadata (JSON and TOML) and as a ``bench.toml`` attachment, the
calibration the run used as a ``calibration.fits`` attachment. A recorder
restarted after a crash writes ``<stem>.part<N>.mcap`` next to the first
file instead of overwriting it (the first file reads back up to its last
flushed chunk).
"""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from rtc.recording.storage import RecordingWriter

from rtc.recording.recorder import Recorder
from rtc.transport import sched, shared_ring
from rtc.transport.runtime import recording_compression
from rtc.transport.shell import NodeContext, Shell, rate_since


def free_path(path: Path) -> Path:
    """``path``, or ``<stem>.part<N><suffix>`` if it exists: a restarted recorder never overwrites."""
    path = Path(path)
    n = 1
    candidate = path
    while candidate.exists() and candidate.stat().st_size > 0:
        candidate = path.with_name(f"{path.stem}.part{n}{path.suffix}")
        n += 1
    return candidate


class RecorderNode:
    """The recorder process.

    Parameters
    ----------
    ctx, shell :
        The node's context and bus handles; ``ctx.record`` is the recording's path.
    config_json, config_toml : str
        The whole bench configuration, as the recording's ``bench`` metadata carries it.
    """

    name = "recorder"

    def __init__(self, ctx: NodeContext, shell: Shell, config_json: str, config_toml: str) -> None:
        if ctx.record is None:
            raise ValueError("the recorder node needs a recording path")
        self.ctx = ctx
        self.path = free_path(ctx.record)
        compression = recording_compression(ctx.runtime.recorder, ctx.rate_hz)
        self.recorder = Recorder(RecordingWriter(self.path, compression=compression), flush_interval_s=0.5)
        toml = config_toml
        t = shell.topics
        # the loop's compiled streams from their senders' shared rings, where they go by local links
        rings = [(key, shared_ring.ring_address(shell.link_address(key)))
                 for key in (t.wfs_frame, t.dm_command, t.dm_state)] if shell.links else []
        self.recorder.start(shell.session, [t.everything], rings=rings)
        self.recorder.add_metadata("bench", {"config_json": config_json, "config_toml": toml,
                                             "root": ctx.root, "clock": ctx.runtime.clock.value,
                                             "loop_rate_hz": repr(ctx.rate_hz),
                                             "started_ns": str(time.time_ns())})
        self.recorder.add_attachment("bench.toml", toml.encode(), "application/toml")
        if ctx.calibration is not None:
            self.recorder.add_attachment("calibration.fits", ctx.calibration.read_bytes(), "application/fits")
        self.t0_ns = time.time_ns()
        self.policy = sched.policy()  # "idle" with runtime.sched.recorder_idle

    def run(self, stop: threading.Event) -> None:
        stop.wait()

    def describe(self) -> dict[str, Any]:
        return {"path": str(self.path), "keys": [self.ctx.topics.everything],
                "compression": self.recorder.writer.compression}

    def state(self) -> dict[str, Any]:
        stats = self.recorder.stats()
        return {**stats, "path": str(self.path), "rate_hz": rate_since(stats["received"], self.t0_ns),
                "sched": self.policy, "cpus": sorted(sched.affinity())}

    def close(self) -> None:
        self.recorder.close()
