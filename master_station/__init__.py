"""master_station process shell (see its issue)."""
