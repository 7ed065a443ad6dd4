"""The probes behind ``ghost bench latency``'s floor and ``ghost bench transport`` measure what they say."""
from __future__ import annotations

from tools.benchmarks import floor, transport


def test_link_hop_echoes_every_datagram_and_times_it():
    out = floor.link_hop(n=50, period_s=2e-3)
    assert out["n"] == 50 and 0 < out["p50_us"] <= out["p99_us"] < 1e5


def test_cold_mvm_times_the_bare_kernel():
    out = floor.cold_mvm(n=20, shape=(64, 128), pause_s=1e-3)
    assert out["n"] == 20 and out["shape"] == [64, 128] and 0 < out["p50_us"] <= out["p99_us"]


def test_ratios_are_the_rate_figures_over_the_floor():
    f = {"cold_mvm": {"p50_us": 10.0, "p99_us": 20.0}, "link_hop": {"p50_us": 5.0, "p99_us": 10.0}}
    rate = {"latency": {"compute": {"p50_us": 30.0, "p99_us": 40.0}, "frame_to_dm": {"p50_us": 40.0, "p99_us": 80.0}}}
    r = floor.ratios(rate, f)
    assert r["compute_p50_over_cold_mvm"] == 3.0 and r["compute_p99_over_cold_mvm"] == 2.0
    assert r["frame_to_dm_p50_over_chain_floor"] == 2.0 and r["frame_to_dm_p99_over_chain_floor"] == 2.0
    assert floor.ratios({"latency": {}}, f)["compute_p50_over_cold_mvm"] is None


def test_transport_probe_counts_every_message_on_the_link_and_on_zenoh():
    for kind, port in (("link", 7981), ("zenoh_ring", 7982), ("link_checked", 7983)):
        out = transport.measure(kind, rate_hz=500.0, seconds=0.4, port=port)
        assert out["messages"] == 200 and out["received"] >= 195, (kind, out)
        assert out["sender_cpu_us_per_msg"] > 0 and out["receiver_cpu_us_per_msg"] > 0


def test_the_attached_monitor_serves_its_page_to_a_browser_and_leaves_nothing_running(tmp_path):
    """``ghost bench latency --monitor``'s load: a ghost monitor process and headless Chromium; both gone after."""
    import os
    import urllib.request

    import pytest

    from rtc.transport import bus
    from tools.benchmarks import monitor_load

    if not monitor_load.CHROMIUM.is_file():
        pytest.skip("Debian's chromium is needed (deploy/install-test-deps.sh)")
    port = bus.free_loopback_port()
    hub = bus.open_session(bus.BusConfig(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        with monitor_load.attached_monitor(port, "probe", tmp_path) as info:
            with urllib.request.urlopen(info["page"], timeout=5.0) as reply:
                assert reply.status == 200 and b"<html" in reply.read().lower()
            pids = (info["monitor_pid"], info["browser_pid"])
            for pid in pids:
                os.kill(pid, 0)  # alive
    finally:
        hub.close()
    for pid in pids:
        try:
            os.kill(pid, 0)
            alive = open(f"/proc/{pid}/stat").read().split()[2] != "Z"
        except (ProcessLookupError, FileNotFoundError):
            alive = False
        assert not alive, pid
