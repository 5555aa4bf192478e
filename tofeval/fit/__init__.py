"""tofeval.fit."""
