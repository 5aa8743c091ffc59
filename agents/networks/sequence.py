"""Sequence models with task-boundary resets: S5 (parallel scan) and an LSTM alternative.

Both share one interface so the belief model and the RL² baseline can swap them:

- ``model.initial_carry()`` -> the carry of a fresh task (a pytree of arrays, no batch axis);
- ``model.apply(params, carry, x, reset, method="step")`` -> ``(carry, y)`` for one input
  ``x`` [H] with a scalar bool ``reset``;
- ``model.apply(params, carry, xs, resets)`` -> ``(carry, ys)`` over a sequence ``xs`` [T, H].

``reset[t] = True`` means "a new task starts at t": the carry is replaced by the initial
carry *before* input ``t`` is consumed, so one scan can run over many task boundaries.
Batch axes are added by the caller with ``jax.vmap``.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Carry = Any


def _reset_operator(left, right):
    """Associative operator of x_t = a_t * x_{t-1} + b_t with resets (Lu et al. 2023).

    An element is (a, b, c): c marks that a reset happened inside the segment, after which
    the segment no longer depends on what came before it.
    """
    a_i, b_i, c_i = left
    a_j, b_j, c_j = right
    keep = 1.0 - c_j
    return (
        a_j * a_i * keep + a_j * c_j,
        (a_j * b_i + b_j) * keep + b_j * c_j,
        c_i * keep + c_j,
    )


class S5Layer(nn.Module):
    """One diagonal complex state-space layer (Smith et al. 2023), zero-order-hold discretised.

    Initialisation is S4D-Lin (Lambda_n = -1/2 + i pi n): a diagonal HiPPO approximation that
    needs no eigendecomposition. The conjugate-symmetric half of the state is kept, so the
    output is 2 Re(C x) + D u.
    """

    features: int
    state_size: int = 32
    dt_min: float = 1e-3
    dt_max: float = 1e-1

    def setup(self):
        p, h = self.state_size, self.features
        self.log_neg_real = self.param("log_neg_real", lambda _: jnp.full((p,), np.log(0.5)))
        self.imag = self.param("imag", lambda _: jnp.pi * jnp.arange(p, dtype=jnp.float32))
        self.log_step = self.param(
            "log_step",
            lambda k: jax.random.uniform(
                k, (p,), minval=np.log(self.dt_min), maxval=np.log(self.dt_max)
            ),
        )
        init = nn.initializers.lecun_normal()
        self.b_re, self.b_im = self.param("B_re", init, (p, h)), self.param("B_im", init, (p, h))
        self.c_re, self.c_im = self.param("C_re", init, (h, p)), self.param("C_im", init, (h, p))
        self.d = self.param("D", nn.initializers.normal(1.0), (h,))

    def _discretised(self):
        lam = -jnp.exp(self.log_neg_real) + 1j * self.imag
        lam_bar = jnp.exp(lam * jnp.exp(self.log_step))
        b_bar = ((lam_bar - 1.0) / lam)[:, None] * (self.b_re + 1j * self.b_im)
        return lam_bar, b_bar, self.c_re + 1j * self.c_im, self.d

    def initial_carry(self) -> Carry:
        return jnp.zeros((self.state_size,), jnp.complex64)

    def __call__(self, carry: Carry, xs: jax.Array, resets: jax.Array) -> tuple[Carry, jax.Array]:
        lam_bar, b_bar, c, d = self._discretised()
        drive = xs.astype(jnp.complex64) @ b_bar.T  # [T, P]
        # Fold the incoming carry into the first element so the scan needs no extra slot.
        first = jnp.where(resets[0], 0.0, lam_bar * carry) + drive[0]
        drive = drive.at[0].set(first)
        flags = resets.astype(jnp.float32).at[0].set(1.0)[:, None]
        decay = jnp.broadcast_to(lam_bar, drive.shape)
        _, states, _ = jax.lax.associative_scan(_reset_operator, (decay, drive, flags))
        ys = 2.0 * (states @ c.T).real + d * xs
        return states[-1], ys

    def step(self, carry: Carry, x: jax.Array, reset: jax.Array) -> tuple[Carry, jax.Array]:
        lam_bar, b_bar, c, d = self._discretised()
        state = jnp.where(reset, 0.0, lam_bar * carry) + b_bar @ x.astype(jnp.complex64)
        return state, 2.0 * (c @ state).real + d * x


class S5(nn.Module):
    """A stack of S5 layers (each: SSM, GELU, dense mix, residual, post-LayerNorm)."""

    features: int = 64
    state_size: int = 32
    num_layers: int = 4

    def setup(self):
        self.layers = [S5Layer(self.features, self.state_size) for _ in range(self.num_layers)]
        self.mixers = [nn.Dense(self.features) for _ in range(self.num_layers)]
        self.norms = [nn.LayerNorm() for _ in range(self.num_layers)]
        self.project_in = nn.Dense(self.features)

    def initial_carry(self) -> Carry:
        return tuple(jnp.zeros((self.state_size,), jnp.complex64) for _ in range(self.num_layers))

    def _run(self, carry, xs, layer_call):
        xs = self.project_in(xs)
        new_carry = []
        for layer, mixer, norm, state in zip(
            self.layers, self.mixers, self.norms, carry, strict=True
        ):
            state, ys = layer_call(layer, state, xs)
            xs = norm(xs + mixer(nn.gelu(ys)))
            new_carry.append(state)
        return tuple(new_carry), xs

    def __call__(self, carry: Carry, xs: jax.Array, resets: jax.Array):
        return self._run(carry, xs, lambda layer, c, u: layer(c, u, resets))

    def step(self, carry: Carry, x: jax.Array, reset: jax.Array):
        return self._run(carry, x, lambda layer, c, u: layer.step(c, u, reset))


class LSTM(nn.Module):
    """A single LSTM layer with the S5 interface (a sequential ``lax.scan``)."""

    features: int = 64

    def setup(self):
        self.project_in = nn.Dense(self.features)
        self.cell = nn.OptimizedLSTMCell(self.features)

    def initial_carry(self) -> Carry:
        zeros = jnp.zeros((self.features,), jnp.float32)
        return (zeros, zeros)

    def step(self, carry: Carry, x: jax.Array, reset: jax.Array):
        carry = jax.tree.map(lambda c: jnp.where(reset, 0.0, c), carry)
        return self.cell(carry, self.project_in(x))

    def __call__(self, carry: Carry, xs: jax.Array, resets: jax.Array):
        step = nn.scan(
            lambda module, c, inputs: module.step(c, *inputs),
            variable_broadcast="params",
            split_rngs={"params": False},
        )
        return step(self, carry, (xs, resets))


SEQUENCE_MODELS = {"s5": S5, "lstm": LSTM}
