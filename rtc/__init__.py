"""The RTC. Its top-level modules are the control law, pure and with no I/O (pipeline,
controllers, safety, telemetry, latency accounting, loop configuration); they may import
``calibration`` and ``devices`` physics only.

Above the law: ``rtc.transport`` (the bus, the wire and the node shell), then the node
packages ``rtc.node`` (the RTC process) and ``rtc.recording`` (MCAP and the recorder).
"""
