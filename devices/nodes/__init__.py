"""Process shells of the devices: each subscribes, calls its core object, publishes.

Each node gets its device from the composition root (``tools.assembly.nodes``)
and meets the others only on the bus (``rtc.transport.keys``); nodes never
import each other.

May import: ``rtc.transport``, ``devices`` physics, ``calibration``; never
``rtc.node``, ``rtc.recording`` or ``tools``.
"""
