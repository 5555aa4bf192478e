"""tofeval.report."""
