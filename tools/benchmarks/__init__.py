"""Benchmarks that print JSON: the core loop, the real-time latency, wake-up jitter.

May import: ``tools.experiments``, ``tools.ops`` and below.
"""
