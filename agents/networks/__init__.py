"""Flax (linen) networks of the Bayes-adaptive agents.

- ``sequence``: S5 (parallel associative scan, resets at task boundaries) and an LSTM with
  the same interface: ``initial_carry()``, ``apply(params, carry, x, reset, method="step")``,
  ``apply(params, carry, xs, resets)``.
- ``heads``: MLP embeddings, the diagonal-Gaussian belief, tanh-Gaussian / categorical /
  Gaussian distribution helpers.
- ``memory``: the observations a carry can remember and the outcome decoder's attention
  over them (``NetworkConfig.memory``).
- ``model``: ``BeliefAgentNet`` (embeddings -> sequence model -> belief -> policy, value,
  outcome, next-state and candidate heads), ``NetworkConfig``, checkpoint bytes.
"""

from agents.networks.model import (
    BeliefAgentNet,
    NetworkConfig,
    init_params,
    initial_carry,
    params_from_bytes,
    params_to_bytes,
)
from agents.networks.sequence import LSTM, S5

__all__ = [
    "LSTM",
    "S5",
    "BeliefAgentNet",
    "NetworkConfig",
    "init_params",
    "initial_carry",
    "params_from_bytes",
    "params_to_bytes",
]
