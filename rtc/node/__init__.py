"""The RTC process: frames in, DM commands out, telemetry, events, control verbs and the calibration over the bus.

May import: ``rtc.transport``, the law, ``calibration``; never ``devices.nodes``, ``rtc.recording`` or ``tools``.
"""
