"""``mmpt sweep`` and ``mmpt report``: the run, its executors and the report."""
