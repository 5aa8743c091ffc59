"""The observations a belief remembers, and the decoder's attention over them.

The sequence model sums a task's history into a fixed summary, and an outcome decoder that
reads only the latent drawn from it has to rebuild the whole function from that summary.
On 20 uniform designs of the ``gp`` prior (D = 1) the shipped decoder's predictive RMSE on
a grid stayed at 0.84-0.91 where the GP posterior's was 0.04 (``benchmarks/belief_fit``).
A ``Memory`` keeps the observations themselves (a ring of ``slots``, in the agent frame),
and ``MemoryAttention`` lets the decoder look up the outcomes measured near the action it is
asked about (the deterministic path of an attentive neural process, Kim et al. 2019); the
latent still carries what is uncertain, so the planner's imagined beliefs stay samples.

Update rule (``remember``), the same in one step, in a window and in the planner: at a
reset the memory empties and the input (a task's empty first input) is not kept; any other
input is the previous action and its outcome, and is written to slot ``count % slots``.
Attention is invariant to slot order, so the ring is never rotated.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from agents.networks.heads import MLP


class Memory(NamedTuple):
    actions: jax.Array  # [slots, A] agent-frame actions
    outcomes: jax.Array  # [slots] their outcomes
    count: jax.Array  # [] observations written since the last reset (int32)

    def valid(self) -> jax.Array:
        """[slots] bool: slots holding an observation."""
        return jnp.arange(self.outcomes.shape[-1]) < self.count

    def forgotten(self) -> Memory:
        """The same slots with nothing valid: attention over it reads zero, so a decoder
        given it answers from the latent alone."""
        return self._replace(count=jnp.zeros_like(self.count))


def empty_memory(slots: int, action_dim: int) -> Memory:
    return Memory(
        jnp.zeros((slots, action_dim), jnp.float32),
        jnp.zeros((slots,), jnp.float32),
        jnp.zeros((), jnp.int32),
    )


def remember(memory: Memory, action: jax.Array, outcome: jax.Array, reset: jax.Array) -> Memory:
    """The memory after one sequence-model input (see the module docstring)."""
    slot = memory.count % memory.outcomes.shape[0]
    kept = Memory(
        memory.actions.at[slot].set(action.astype(jnp.float32)),
        memory.outcomes.at[slot].set(jnp.asarray(outcome, jnp.float32)),
        memory.count + 1,
    )
    empty = empty_memory(*memory.actions.shape)
    return jax.tree.map(lambda e, k: jnp.where(reset, e, k), empty, kept)


def remember_all(
    memory: Memory, actions: jax.Array, outcomes: jax.Array, resets: jax.Array
) -> tuple[Memory, Memory]:
    """``remember`` over a window (``actions`` [T, A], ``outcomes`` [T], ``resets`` [T]):
    the final memory and the memory after each input, stacked on a leading axis [T]."""

    def step(memory, inputs):
        memory = remember(memory, *inputs)
        return memory, memory

    return jax.lax.scan(step, memory, (actions, outcomes, resets))


class MemoryAttention(nn.Module):
    """Multi-head attention from an action to the remembered (action, outcome) pairs: keys
    embed the remembered actions, values embed the pairs. With nothing remembered the
    readout is zero rather than an average over empty slots."""

    widths: tuple[int, ...] = (64, 32)
    heads: int = 4

    @nn.compact
    def __call__(self, action: jax.Array, memory: Memory) -> jax.Array:
        embed_key = MLP(self.widths)  # one embedding for the query and the keys
        query = embed_key(action)[None]
        keys = embed_key(memory.actions)
        values = MLP(self.widths)(jnp.concatenate([memory.actions, memory.outcomes[:, None]], -1))
        valid = memory.valid()
        readout = nn.MultiHeadDotProductAttention(
            num_heads=self.heads, qkv_features=self.widths[-1], out_features=self.widths[-1]
        )(query, keys, values, mask=valid[None, None, :])[0]
        return jnp.where(jnp.any(valid), readout, 0.0)
