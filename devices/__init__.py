"""Physical models of the GHOST bench: optics, sensors, deformable mirror, SLM, science camera.

Every object here is a plain Python object with no I/O: arrays in, arrays out.
"""
