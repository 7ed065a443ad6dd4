"""Physical models of the GHOST bench: optics, sensors, deformable mirror, SLM, science camera.

Every module here is a plain Python object with no I/O: arrays in, arrays out.
It may import ``calibration`` (the KL covariance and basis), never ``rtc`` or
``tools``. The process shells of the devices live in ``devices.nodes``.
"""
