"""Composition and user tools, above everything else: ``tools.assembly`` (configuration and
the one composition root), then ``tools.replay``, ``tools.ops``, ``tools.experiments``,
``tools.benchmarks`` and ``tools.cli``, each importing only those before it.
"""
