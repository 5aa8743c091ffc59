"""Training of the Bayes-adaptive agents.

- ``tasks``: the padded, standardised view of the simulator priors (``TaskFamily``) and the
  two reward modes;
- ``belief_model``: hyper-states ``(s, phi)`` and the planner ``Model`` over them;
- ``acting``: belief-SMC decisions, held-out regret, predictive surprise (OOD statistics);
- ``buffer``: the fixed-shape circular replay buffer;
- ``schedules``: the cosine annealing of learning rates, exploration and entropy bonuses;
- ``varibased``: VariBAsED (source Alg. 4, loss Eq. 4.11), one jit-compiled iteration;
- ``train``: ``train(agent=..., steps=..., seed=...)``, checkpoint + model card.
"""
