"""Recordings: the MCAP storage (writer and reader), the bus recorder and its node.

May import: ``rtc.transport``; never another node package or ``tools``.
"""
