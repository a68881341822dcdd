"""``mmpt tune``: the run, the loss and the held-out report."""
