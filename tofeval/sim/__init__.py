"""tofeval.sim."""
