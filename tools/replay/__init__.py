"""Replaying and summarising recordings.

May import: ``tools.assembly`` and below.
"""
