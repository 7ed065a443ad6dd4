"""Running the distributed bench: ``ghost up``'s supervisor, the Zenoh hub, the live monitor.

May import: ``tools.replay.replay``, ``tools.assembly`` and below.
"""
