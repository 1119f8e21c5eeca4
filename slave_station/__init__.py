"""slave_station process shell (see its issue)."""
