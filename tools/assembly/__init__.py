"""Configuration and composition: the BenchConfig model, the one place where
objects are built from it (``build``), the cache, the in-process lockstep loop and the node
processes' main.

May import: everything below it (``calibration``, ``devices``, ``rtc``); no other ``tools`` package.
"""
