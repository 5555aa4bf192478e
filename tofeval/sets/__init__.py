"""tofeval.sets."""
