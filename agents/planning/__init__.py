"""Pure-JAX SMC planners (bootstrap, TRT-SMC, belief-SMC) and batch/pending helpers."""
