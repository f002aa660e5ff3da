"""Products of small matrices written as broadcasts and sums.

On the CPU, XLA turns every ``dot`` into a library call that cannot fuse with the
elementwise work around it; for the few-by-few matrices of a controller cycle (state
Jacobians, RLS covariances) the call overhead is most of the cost, and inside a loop it
is paid every iteration. The same products as broadcast-multiply-and-sum fuse into the
surrounding kernels (measured 2-2.5x faster adjoint sweeps and RLS updates). Use these
only for small operands: the broadcast materialises ``n^3`` products.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def matvec(a: jax.Array, v: jax.Array) -> jax.Array:
    """``a @ v`` for a small ``(n, m)`` matrix and an ``(m,)`` vector."""
    return jnp.sum(a * v[None, :], axis=1)


def transpose_times(a: jax.Array, v: jax.Array) -> jax.Array:
    """``a^T v`` for a small ``(n, m)`` matrix and an ``(n,)`` vector."""
    return jnp.sum(a * v[:, None], axis=0)


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a @ b`` for small ``(n, k)`` and ``(k, m)`` matrices."""
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def congruence(f: jax.Array, w: jax.Array) -> jax.Array:
    """``f^T w f`` for a small ``(n, m)`` ``f`` and ``(n, n)`` ``w``."""
    return jnp.sum(f[:, :, None] * matmul(w, f)[:, None, :], axis=0)


def take(a: jax.Array, indices) -> jax.Array:
    """``a[indices]`` along the first axis for indices known when tracing.

    Static slices fuse with their consumers; a ``gather`` (what indexing with an
    index array becomes) is a kernel of its own.
    """
    idx = [int(i) for i in indices]
    if idx and idx == list(range(idx[0], idx[0] + len(idx))):
        return a[idx[0] : idx[0] + len(idx)]
    return jnp.stack([a[i] for i in idx]) if idx else a[:0]


def put(base: jax.Array, indices, values: jax.Array) -> jax.Array:
    """``base`` with ``base[indices] = values`` (first axis, static distinct indices)."""
    idx = [int(i) for i in indices]
    if idx == list(range(base.shape[0])):
        return values
    position = {i: k for k, i in enumerate(idx)}
    return jnp.stack(
        [values[position[i]] if i in position else base[i] for i in range(base.shape[0])]
    )


def all_finite(*arrays: jax.Array) -> jax.Array:
    """Whether every entry of every array is finite, as one reduction.

    ``jnp.all(jnp.isfinite(a)) & jnp.all(jnp.isfinite(b))`` is a reduction kernel per
    array; over the concatenation (which fuses into the reduction) it is one.
    """
    flat = [jnp.ravel(jnp.asarray(a)).astype(jnp.float64) for a in arrays]
    return jnp.all(jnp.isfinite(jnp.concatenate(flat)))
