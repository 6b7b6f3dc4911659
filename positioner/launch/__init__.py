"""Starting runs: the launcher (the supervisor of the node processes), the in-process runner, run metadata, warm-up."""
