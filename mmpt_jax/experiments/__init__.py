"""What a user runs: simulate, fidelity, sweep, tune, bench and the statistics.

``sweep``, ``tune`` and ``bench`` do not import each other. Imports: any layer
above.
"""
