"""netem process shell (see its issue)."""
