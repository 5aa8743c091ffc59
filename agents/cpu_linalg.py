"""Batched Cholesky factors and triangular solves lowered to XLA's own algorithms on CPU.

jaxlib 0.10's CPU LAPACK kernels split a batch over XLA's intra-op thread pool and block the
pool thread that runs them until the pieces are done. When two such kernels run at once (two
independent batched solves in one program, or two programs) they can hold every pool
thread and wait on each other for ever: a server merging 32 GP proposals hung this way on
2 cores (gdb: both pool threads in ``ParallelBatchMap``). Importing this module (``agents``
does) lowers the batched forms of ``cholesky`` and ``triangular_solve`` to the HLO ops,
which XLA expands into plain loops, and leaves the unbatched forms on LAPACK, which is
faster for them and never splits. Code that wants LAPACK speed for a batch maps over it
(``jax.lax.map``) instead of vmapping. Differentiation rules are the primitives' own, so
gradients do not change.
"""

from __future__ import annotations

from jax._src.lax import linalg  # the lowering rules live in jax's private module
from jax.interpreters import mlir


def _batched(ctx) -> bool:
    return any(aval.shape[:-2] for aval in ctx.avals_in)


def _cholesky(ctx, operand):
    if _batched(ctx):
        return linalg._cholesky_lowering(ctx, operand)
    return linalg._cholesky_cpu_lowering(ctx, operand)


def _triangular_solve(ctx, a, b, **params):
    if _batched(ctx):
        return linalg._triangular_solve_lowering(ctx, a, b, **params)
    return linalg._triangular_solve_cpu_lower(ctx, a, b, **params)


mlir.register_lowering(linalg.cholesky_p, _cholesky, platform="cpu")
mlir.register_lowering(linalg.triangular_solve_p, _triangular_solve, platform="cpu")
