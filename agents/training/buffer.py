"""A circular replay buffer of fixed shape over parallel environment streams.

Storage is ``[num_envs, capacity, ...]`` per leaf of a transition pytree. All streams are
written in lockstep (one rollout segment of ``U`` steps at a time), so one write pointer
and one fill count serve every stream. Windows are contiguous in time within one stream;
they may cross task boundaries (the transitions carry reset flags the loss respects).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

PyTree = Any


class Buffer(NamedTuple):
    data: PyTree  # leaves [num_envs, capacity, ...]
    pointer: jax.Array  # int32: next write position
    filled: jax.Array  # int32: valid steps per stream


def empty(example: PyTree, num_envs: int, capacity: int) -> Buffer:
    """A buffer shaped after one unbatched transition ``example``."""
    data = jax.tree.map(
        lambda x: jnp.zeros((num_envs, capacity) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return Buffer(data, jnp.array(0, jnp.int32), jnp.array(0, jnp.int32))


def capacity(buffer: Buffer) -> int:
    return jax.tree.leaves(buffer.data)[0].shape[1]


def write(buffer: Buffer, segment: PyTree) -> Buffer:
    """Append a segment with leaves ``[num_envs, U, ...]`` (U <= capacity)."""
    size = capacity(buffer)
    steps = jax.tree.leaves(segment)[0].shape[1]
    index = (buffer.pointer + jnp.arange(steps)) % size
    data = jax.tree.map(lambda d, s: d.at[:, index].set(s), buffer.data, segment)
    return Buffer(data, (buffer.pointer + steps) % size, jnp.minimum(buffer.filled + steps, size))


def sample_windows(buffer: Buffer, key: jax.Array, count: int, length: int) -> PyTree:
    """``count`` windows of ``length`` consecutive steps, uniformly over valid starts:
    leaves ``[count, length, ...]``. Needs ``filled >= length``."""
    size = capacity(buffer)
    num_envs = jax.tree.leaves(buffer.data)[0].shape[0]
    env_key, start_key = jax.random.split(key)
    env = jax.random.randint(env_key, (count,), 0, num_envs)
    offset = jax.random.randint(start_key, (count,), 0, buffer.filled - length + 1)
    oldest = buffer.pointer - buffer.filled
    index = (oldest + offset[:, None] + jnp.arange(length)) % size
    return jax.tree.map(lambda d: d[env[:, None], index], buffer.data)
