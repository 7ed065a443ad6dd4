"""The RTC's transport: the Zenoh bus, the wire format, key expressions, the local link,
input queues, scheduling, the node shell and the [runtime] settings.

May import: the law (``rtc`` top level), ``devices`` physics, ``calibration``; never a node package or ``tools``.
"""
