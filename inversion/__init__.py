"""inversion: parallel random-forest Bayesian optimisation, polish, identifiability, diagnosis."""
