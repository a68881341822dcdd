"""``mmpt tune``: the command (run), its config, the training loop, the loss and
the held-out report."""
