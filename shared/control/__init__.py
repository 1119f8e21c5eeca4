"""Control laws: the funnel, the fuzzy basis, the PPC and the baselines, and their factory."""
