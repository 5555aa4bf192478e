"""tofeval.runner."""
