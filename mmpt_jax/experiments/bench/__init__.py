"""``mmpt bench``: the QP solver's and the planning step's benchmarks."""
