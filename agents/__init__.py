"""Networks, belief models, planners, training, baselines and checkpoints."""

from agents import cpu_linalg  # noqa: F401  before any agent compiles a batched solve
