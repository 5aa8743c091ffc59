"""Networks, belief models, planners, training, baselines and checkpoints."""
