"""A user's own effects package (worked example for issue 5: a user-written effect class)."""
