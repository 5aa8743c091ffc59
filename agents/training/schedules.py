"""The one annealing schedule training uses: a cosine over a number of updates, or none."""

from __future__ import annotations

import optax


def cosine_decay(value: float, updates: int, final_fraction: float) -> optax.Schedule:
    """``value`` cosine-decayed to ``final_fraction`` of it over ``updates`` steps; constant
    when ``updates`` is 0 (no decay)."""
    if updates <= 0:
        return optax.constant_schedule(value)
    return optax.cosine_decay_schedule(value, updates, alpha=final_fraction)
