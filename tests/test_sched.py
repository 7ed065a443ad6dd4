"""Thread scheduling of the loop threads: real-time where permitted, a clean fallback otherwise."""
from __future__ import annotations

import os
import sys
import threading
import time

import pytest

from rtc.transport import sched


def in_thread(fn):
    out: list = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling calls")
def test_a_thread_goes_real_time_and_back_or_says_it_may_not():
    def go() -> tuple[bool, str, str]:
        ok = sched.set_realtime(7)
        during = sched.policy()
        sched.set_normal(5)
        return ok, during, sched.policy()

    ok, during, after = in_thread(go)
    assert during == ("fifo:7" if ok else f"other:nice {os.getpriority(os.PRIO_PROCESS, 0)}")
    assert after == "other:nice 5"
    assert sched.policy() == f"other:nice {os.getpriority(os.PRIO_PROCESS, 0)}"  # this thread untouched


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling calls")
def test_a_real_time_thread_computes_as_an_ordinary_one_and_goes_back():
    def go() -> tuple[bool, str, str, str]:
        ok = sched.set_realtime(6)
        before = sched.policy()
        with sched.ordinary():
            during = sched.policy()
        return ok, before, during, sched.policy()

    ok, before, during, after = in_thread(go)
    if not ok:
        pytest.skip("SCHED_FIFO not permitted here")
    assert (before, during, after) == ("fifo:6", f"other:nice {os.getpriority(os.PRIO_PROCESS, 0)}", "fifo:6")

    def plain() -> str:  # a thread that is not real-time is left as it is
        sched.set_normal(3)
        with sched.ordinary():
            return sched.policy()

    assert in_thread(plain) == "other:nice 3"


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling calls")
def test_a_lock_s_ceiling_raises_its_holder_and_gives_it_back_its_own_policy_and_nice():
    from rtc.node.frame_path import FrameLock

    lock = FrameLock()
    lock.ceiling = 4

    def ordinary() -> tuple[str, str, str, str]:
        sched.set_normal(3)
        with lock:
            during = sched.policy()
            with lock:  # reentrant: still raised, and back only at the outer release
                inner = sched.policy()
            after_inner = sched.policy()
        return during, inner, after_inner, sched.policy()

    during, inner, after_inner, after = in_thread(ordinary)
    if during.startswith("other"):
        pytest.skip("SCHED_FIFO not permitted here")
    assert (during, inner, after_inner, after) == ("fifo:4", "fifo:4", "fifo:4", "other:nice 3")

    def reviewing() -> tuple[str, str]:
        sched.set_normal(2)
        with lock.reviewing():
            during = sched.policy()
        return during, sched.policy()

    assert in_thread(reviewing) == ("fifo:4", "other:nice 2")

    def higher() -> tuple[str, str]:  # a thread above the ceiling stays where it is
        sched.set_realtime(6)
        with lock:
            during = sched.policy()
        return during, sched.policy()

    assert in_thread(higher) == ("fifo:6", "fifo:6")
    with sched.raised(0):  # no ceiling: nothing changes
        assert sched.policy() == f"other:nice {os.getpriority(os.PRIO_PROCESS, 0)}"


def test_priority_zero_leaves_the_thread_alone():
    assert in_thread(lambda: (sched.set_realtime(0), sched.policy())) == (False, sched.policy())


def test_the_jitter_probe_counts_every_wakeup_and_its_lateness():
    from tools.benchmarks.jitter import measure_wakeups

    before = sched.policy()
    out = measure_wakeups(0.3, period_s=2e-3, rt_priority=7, loop_rate_hz=1000.0)
    assert out["wakeups"] == 150
    assert out["policy"] in ("fifo:7", f"other:nice {os.getpriority(os.PRIO_PROCESS, 0)}")
    assert 0 <= out["p50_us"] <= out["p99_us"] <= out["p999_us"] <= out["max_us"]
    assert 0 <= out["late_over_loop_period"] <= out["late_over_1ms"] <= out["wakeups"]  # 1 kHz period = 1 ms
    assert sched.policy() == before  # the probe ran in its own thread: ours is untouched
    assert out["cpu_latency"] == "system default"
    assert len(out["late_events"]) == min(out["late_over_loop_period"], 200)
    assert all(e["late_us"] > 1000.0 and abs(e["t_ns"] - time.time_ns()) < 60e9 for e in out["late_events"])
    with pytest.raises(ValueError):
        measure_wakeups(0.0)


def test_the_jitter_probe_runs_on_the_cpu_asked_for_and_refuses_one_it_may_not_use():
    from tools.benchmarks.jitter import measure_wakeups

    cpu = max(os.sched_getaffinity(0))
    assert measure_wakeups(0.05, period_s=5e-3, rt_priority=0, cpu=cpu)["cpus"] == str(cpu)
    with pytest.raises(ValueError, match="not one this process may use"):
        measure_wakeups(0.05, cpu=4096)


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="Linux thread names")
def test_threads_a_library_started_are_found_by_name_and_made_real_time():
    ready, done = threading.Event(), threading.Event()
    tids: list[int] = []

    def library_thread() -> None:  # stands for a zenoh worker: an OS thread name, not a Python one
        tids.append(threading.get_native_id())
        with open(f"/proc/self/task/{tids[0]}/comm", "w") as fh:
            fh.write("ghosttest-0")
        ready.set()
        done.wait(5)

    t = threading.Thread(target=library_thread, daemon=True)
    t.start()
    try:
        assert ready.wait(5)
        assert sched.threads_named(("ghosttest-",)) == [(tids[0], "ghosttest-0")]
        raised = sched.set_threads_realtime(6, ("ghosttest-",))
        if raised:
            assert raised == ["ghosttest-0"]
            assert os.sched_getscheduler(tids[0]) == os.SCHED_FIFO
            assert os.sched_getparam(tids[0]).sched_priority == 6
        else:  # not permitted here: left alone
            assert os.sched_getscheduler(tids[0]) == os.SCHED_OTHER
        assert sched.policy() != "fifo:6"  # the calling thread is untouched
        assert sched.set_threads_realtime(0, ("ghosttest-",)) == []
    finally:
        done.set()
        t.join(5)


def test_a_cpu_latency_request_holds_until_closed_or_says_it_may_not(tmp_path, caplog):
    device = tmp_path / "cpu_dma_latency"  # stands for /dev/cpu_dma_latency: what is written, and when
    device.write_bytes(b"")
    with sched.CpuLatencyRequest(0, str(device)) as request:
        assert request.active and request.describe() == "0 us"
        assert device.read_bytes() == (0).to_bytes(4, sys.byteorder)  # a 32-bit int, as the kernel reads it
    assert not request.active and request.describe() == "system default"
    request.close()  # twice is fine
    untouched = tmp_path / "untouched"
    untouched.write_bytes(b"")
    with sched.CpuLatencyRequest(-1, str(untouched)) as request:  # negative: ask for nothing
        assert not request.active and untouched.read_bytes() == b""
    missing = sched.CpuLatencyRequest(0, str(tmp_path / "absent"))
    assert not missing.active and missing.describe() == "system default"
    assert any("wake-up latency" in r.message for r in caplog.records)


def test_the_rtc_gets_a_cpu_of_its_own_and_the_other_nodes_the_rest():
    available = os.sched_getaffinity(0)
    if len(available) < 2:
        assert sched.cpu_plan("rtc", True) is None
        return
    top = max(available)
    assert sched.cpu_plan("rtc", True) == {top}
    assert sched.cpu_plan("wfs", True) == available - {top}
    low = min(available)
    assert sched.cpu_plan("rtc", True, low) == {low} and low not in sched.cpu_plan("dm", True, low)
    assert sched.cpu_plan("rtc", False) is None
    assert sched.cpu_plan("rtc", True, 4096) is None  # not a CPU of this machine: left alone


def test_the_loop_threads_share_one_cpu_and_every_other_thread_has_the_rest():
    available = os.sched_getaffinity(0)
    if len(available) < 2:
        assert sched.cpu_plan("rtc", False, share_loop=True) is None and sched.loop_cpus(True) is None
        return
    top = max(available)
    assert sched.cpu_plan("slm", False, share_loop=True) == available - {top}  # at the loop's priority
    for node in ("rtc", "dm", "wfs", "recorder", "sci"):  # left alone: the loop's threads preempt theirs
        assert sched.cpu_plan(node, False, share_loop=True) is None
    assert sched.cpu_plan("rtc", True, share_loop=True) == {top}  # an isolated RTC keeps its CPU
    assert sched.loop_cpus(True) == {top} and sched.loop_cpus(False) is None
    assert sched.loop_cpus(True, 4096) is None  # not a CPU of this machine: left where the process runs


def test_a_node_pinned_to_the_rest_moves_its_loop_thread_to_the_loop_cpu():
    import subprocess

    available = os.sched_getaffinity(0)
    if len(available) < 2:
        pytest.skip("one CPU: nothing to share")
    top = max(available)
    code = ("import threading, os; from rtc.transport import sched\n"
            "assert sched.pin_process(sched.cpu_plan('slm', False, share_loop=True))\n"
            "cpus = sched.loop_cpus(True)\n"  # asked after the process was pinned: still the top CPU
            "seen = []\n"
            "t = threading.Thread(target=lambda: (sched.pin_thread(cpus), seen.append(sched.cpus()))); t.start()\n"
            "t.join(); print(sched.cpus(), seen[0])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    process_cpus, thread_cpus = out.stdout.split()
    assert thread_cpus == str(top) and str(top) not in process_cpus.replace("-", ",").split(",")


def test_pinning_moves_every_thread_of_the_process(tmp_path):
    import subprocess

    cpu = min(os.sched_getaffinity(0))
    code = ("import threading, time, os; from rtc.transport import sched\n"
            "t = threading.Thread(target=time.sleep, args=(1,)); t.start()\n"
            f"assert sched.pin_process({{{cpu}}})\n"
            "late = []; u = threading.Thread(target=lambda: late.append(sched.cpus())); u.start(); u.join()\n"
            "print(sched.cpus(), os.sched_getaffinity(t.native_id), late[0])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.split() == [str(cpu), f"{{{cpu}}}", str(cpu)]


def test_the_loop_threads_share_a_cpu_only_where_the_rtc_is_not_isolated_and_recordings_compress_up_to_1_khz():
    from rtc.transport.runtime import (Compression, Isolation, RecorderNodeConfig, SchedConfig,
                                       recording_compression, shares_loop_cpu)

    auto = SchedConfig()
    assert not shares_loop_cpu(auto, 350.0) and not shares_loop_cpu(auto, 1000.0)  # the RTC is isolated there
    assert shares_loop_cpu(auto, 5000.0)
    assert not shares_loop_cpu(SchedConfig(share_loop_cpu=Isolation.off), 5000.0)
    assert shares_loop_cpu(SchedConfig(isolate_rtc=Isolation.off), 350.0)
    assert not shares_loop_cpu(SchedConfig(isolate_rtc=Isolation.on, share_loop_cpu=Isolation.on), 5000.0)
    assert recording_compression(RecorderNodeConfig(), 350.0) == "lz4"
    assert recording_compression(RecorderNodeConfig(), 5000.0) == "none"
    assert recording_compression(RecorderNodeConfig(compression=Compression.zstd), 5000.0) == "zstd"


def test_the_zenoh_copies_batch_window_is_2_ms_up_to_1_khz_and_20_ms_above_unless_set():
    import pydantic

    from rtc.transport.runtime import BusSection, batch_window_us

    assert batch_window_us(BusSection(), 350.0) == 2000 and batch_window_us(BusSection(), 1000.0) == 2000
    assert batch_window_us(BusSection(), 5000.0) == 20000
    assert batch_window_us(BusSection(batch_us=6000), 5000.0) == 6000
    assert batch_window_us(BusSection(batch_us=0), 5000.0) == 0
    with pytest.raises(pydantic.ValidationError):
        BusSection(batch_us=-1)
