"""The paper's experiments and campaigns, their rows, reports and figures.

May import: ``tools.ops``, ``tools.replay.replay``, ``tools.assembly`` and below.
"""
