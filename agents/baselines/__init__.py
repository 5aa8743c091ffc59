"""Classic agents that need no training: GP Bayesian optimisation, bandit policies, random."""
