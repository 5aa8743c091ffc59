"""Pure-JAX task priors: what campaigns look like (training, tests, demos)."""
