"""Process shells of the devices: each subscribes, calls its core object, publishes.

Nodes never import each other; they meet only on the bus (see ``rtc.keys``).
"""
