"""``ghost bench transport``: the CPU cost of one message on each of the bench's transports.

Two processes on loopback, one publishing a WFS frame's size (2.6 kB, the
64-byte wire header as attachment) at a steady rate for a few seconds, the
other receiving. Each process reads its own CPU time (user + system, all
threads: Zenoh's included) before and after, and the figure reported is CPU
microseconds per message on each side. The kinds:

* ``zenoh_callback``: Zenoh put; a Python callback on Zenoh's thread decodes
  the header (``rtc.transport.bus.subscribe`` style);
* ``zenoh_ring``: Zenoh put; a ring channel that a Python thread drains
  in batches every 10 ms (no Python per message on arrival);
* ``zenoh_none``: Zenoh put with nobody subscribed (the publisher's cost
  alone);
* ``link``: one local-link datagram (``rtc.transport.local_link``) to a
  thread blocked on it, which reads only its header's identity;
* ``link_checked``: the loop's own hop: a real wire sample (a WFS frame of
  that size, uint16) written and sent by the compiled sender
  (``rtc.transport.native.LinkOutbox``), received and checked in full by
  the compiled receiver (``LinkInbox.take``: header, size, dtype, shape),
  then made into a ``Sample`` as the RTC's queue does.

At 5 kHz the loop moves three streams (frame, command, DM state), each on
the link and on Zenoh, so these costs times 15 000 per second are what the
transport takes from two cores before any physics or control runs.
"""
from __future__ import annotations

import multiprocessing
import os
import time
from typing import Any

KINDS = ("zenoh_callback", "zenoh_ring", "zenoh_none", "link", "link_checked")
LINKS = ("link", "link_checked")
PAYLOAD_BYTES = 2592
HEADER_BYTES = 64


def _cpu_s() -> float:
    """CPU seconds of this process, every thread (``CLOCK_PROCESS_CPUTIME_ID``: ns resolution; ``os.times``
    counts 10 ms ticks, which a short probe's few milliseconds rounded to 0)."""
    return time.process_time()


def _session(port: int, listen: bool):
    """A peer session listening on ``port``, or connecting to it (``GHOST_BENCH_LOWLATENCY``: low latency)."""
    from rtc.transport import bus

    endpoint = [f"tcp/127.0.0.1:{port}"]
    lowlatency = bool(os.environ.get("GHOST_BENCH_LOWLATENCY"))
    config = (bus.BusConfig(listen=endpoint, lowlatency=lowlatency) if listen
              else bus.BusConfig(listen=[], connect=endpoint, lowlatency=lowlatency))
    return bus.open_session(config)


def _receiver(kind: str, port: int, key: str, address: bytes, ready, done, result) -> None:
    import threading

    import zenoh

    from rtc.transport import local_link, wire

    got = [0]
    session = None if kind in LINKS else _session(port, listen=True)
    threads = []
    if kind == "zenoh_callback":
        def on_sample(zs: zenoh.Sample) -> None:
            att = zs.attachment
            wire.identity(None if att is None else att.to_bytes())
            zs.payload.to_bytes()
            got[0] += 1
        sub = session.declare_subscriber(key, on_sample)
    elif kind == "zenoh_ring":
        sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(4096))

        def drain() -> None:
            while not done.is_set():
                time.sleep(0.01)
                while (zs := sub.try_recv()) is not None:
                    att = zs.attachment
                    wire.identity(None if att is None else att.to_bytes())
                    zs.payload.to_bytes()
                    got[0] += 1
        threads.append(threading.Thread(target=drain, daemon=True))
    elif kind == "link":
        rx = local_link.LinkReceiver(address, timeout_s=0.2)

        def receive() -> None:
            while not done.is_set():
                datagram = rx.recv()
                if datagram:
                    wire.identity(datagram[:HEADER_BYTES])
                    got[0] += 1
        threads.append(threading.Thread(target=receive, daemon=True))
    elif kind == "link_checked":
        from rtc.transport import native
        rx = local_link.LinkReceiver(address, timeout_s=0.2)
        inbox = native.LinkInbox(rx.fileno(), ("<u2", (PAYLOAD_BYTES // 2,)), False, key)
        native.warm_up()

        def receive_checked() -> None:
            while not done.is_set():
                received, _n, good, row, _t, _w = inbox.take(True)
                if row >= 0:
                    inbox.sample(row)
                got[0] += good
        threads.append(threading.Thread(target=receive_checked, daemon=True))
    for t in threads:
        t.start()
    cpu0 = _cpu_s()
    ready.set()
    done.wait()
    cpu = _cpu_s() - cpu0
    for t in threads:
        t.join(1.0)
    result.put((cpu, got[0]))
    if session is not None:
        session.close()


def measure(kind: str, rate_hz: float = 5000.0, seconds: float = 3.0, port: int = 7999) -> dict[str, Any]:
    """One kind: CPU microseconds per message on each side (see module docstring)."""
    from rtc.transport import local_link

    key = "ghostbench/transport"
    address = b"\0ghost-transport-bench:%d" % os.getpid()
    ctx = multiprocessing.get_context("spawn")
    ready, done, result = ctx.Event(), ctx.Event(), ctx.Queue()
    child = None
    if kind != "zenoh_none":
        child = ctx.Process(target=_receiver, args=(kind, port, key, address, ready, done, result), daemon=True)
        child.start()
        if not ready.wait(30.0):
            raise RuntimeError(f"{kind}: the receiver did not start")
    session = None if kind in LINKS else _session(port, listen=kind == "zenoh_none")
    sender = local_link.LinkSender(address) if kind in LINKS else None
    publisher = None if session is None else session.declare_publisher(key)
    outbox, frame = None, None
    if kind == "link_checked":
        import numpy as np

        from rtc.transport import native
        native.warm_up()
        outbox = native.LinkOutbox(sender.fileno(), address)
        frame = np.zeros(PAYLOAD_BYTES // 2, np.uint16)
    time.sleep(1.0)  # discovery
    payload, header = bytes(PAYLOAD_BYTES), bytes(HEADER_BYTES)
    n = int(rate_hz * seconds)
    period = 1.0 / rate_hz
    cpu0, t0 = _cpu_s(), time.perf_counter()
    for i in range(n):
        if outbox is not None:
            outbox.send(frame, native.U2, i, 0, 0, 0)
        elif sender is not None:
            sender.send(header, payload)
        else:
            publisher.put(payload, attachment=header)
        left = t0 + (i + 1) * period - time.perf_counter()
        if left > 0:
            time.sleep(left)
    cpu_pub = _cpu_s() - cpu0
    time.sleep(0.2)
    out: dict[str, Any] = {"messages": n, "rate_hz": rate_hz, "sender_cpu_us_per_msg": 1e6 * cpu_pub / n}
    if child is not None:
        done.set()
        cpu_sub, got = result.get(timeout=10.0)
        child.join(5.0)
        out.update({"received": got, "receiver_cpu_us_per_msg": 1e6 * cpu_sub / max(got, 1)})
    if publisher is not None:
        publisher.undeclare()
    if session is not None:
        session.close()
    if sender is not None:
        sender.close()
    return out


def run_transport_bench(rate_hz: float = 5000.0, seconds: float = 3.0, port: int = 7999) -> dict[str, Any]:
    """Every kind, one after the other; the sender paces itself with sleeps (its idle time costs no CPU)."""
    return {"payload_bytes": PAYLOAD_BYTES, "cpus": os.cpu_count(),
            "kinds": {k: measure(k, rate_hz, seconds, port + i) for i, k in enumerate(KINDS)}}
