"""tofeval.cli."""
